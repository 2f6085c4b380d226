# The image of every node of the KubeRay cluster: Ray 2.61 (Python 3.11, CUDA) with sqs and its `cuda` extra
# (torchvision's fused deformable convolution, gsplat) installed, its pipelines and dataset cards at /home/ray/sqs.
#   docker build -f cluster/Dockerfile -t REGISTRY/sqs:0.1.0 .
#   docker push REGISTRY/sqs:0.1.0      # prints the digest: put REGISTRY/sqs@sha256:<digest> in
#                                       # cluster/raycluster.yaml and cluster/rayjob.yaml (cluster/README.md)
# The dependencies are installed at the versions in cluster/constraints.txt (those the tests passed with); the
# image runs as the base image's non-root `ray` user (uid 1000, group 100), as the manifests' securityContext asks.
FROM rayproject/ray:2.61.0-py311-gpu
# The GPU architectures CUDA extensions are compiled for (T4, A100, A10G, L4, H100), and where torch keeps them:
# set for the whole image, so that the build below and any extension a node loads at run time agree, and a
# node finds gsplat's build instead of compiling its own at step 1.
ENV TORCH_CUDA_ARCH_LIST="7.5;8.0;8.6;8.9;9.0" \
    TORCH_EXTENSIONS_DIR=/home/ray/.cache/torch_extensions
WORKDIR /home/ray/sqs
COPY --chown=ray:users pyproject.toml README.md ./
COPY --chown=ray:users cluster/constraints.txt ./cluster/
COPY --chown=ray:users sqs ./sqs
COPY --chown=ray:users pipelines ./pipelines
COPY --chown=ray:users datasets ./datasets
RUN pip install --no-cache-dir -c cluster/constraints.txt -e ".[cuda]"
USER ray
# gsplat's CUDA extension, built once here as the user the nodes run as, into TORCH_EXTENSIONS_DIR (its wheel
# holds no compiled code; sqs/model/splat/gsplat_backend.py loads this build). The build fails here, not on a
# node, when the image has no CUDA toolkit or one whose major version differs from torch's.
RUN python -c "from gsplat.cuda._backend import _C; assert _C is not None, 'gsplat: no CUDA toolkit in the image'"
