# The image of every node of the KubeRay cluster: Ray 2.61 (Python 3.11, CUDA) with sqs installed, its
# pipelines and dataset cards at /home/ray/sqs.
#   docker build -f cluster/Dockerfile -t REGISTRY/sqs:0.1.0 .
#   docker push REGISTRY/sqs:0.1.0      # then put that name in cluster/raycluster.yaml and cluster/rayjob.yaml
FROM rayproject/ray:2.61.0-py311-gpu
WORKDIR /home/ray/sqs
COPY --chown=ray:users pyproject.toml README.md ./
COPY --chown=ray:users sqs ./sqs
COPY --chown=ray:users pipelines ./pipelines
COPY --chown=ray:users datasets ./datasets
RUN pip install --no-cache-dir -e .
