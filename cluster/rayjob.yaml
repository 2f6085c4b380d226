# The whole pipeline as one KubeRay RayJob (KubeRay >= 1.5.1, ray.io/v1): KubeRay creates a Ray cluster for the
# job, runs the entrypoint on its head, and deletes the cluster when the job ends.
#   kubectl create secret generic sqs-ray-token --from-literal=auth_token=$(openssl rand -hex 32)
#   kubectl apply -f cluster/pvc.yaml -f cluster/rayjob.yaml
#   kubectl get rayjob sqs-smoke -w;  kubectl logs -f job/sqs-smoke    # the driver's progress line
# Outputs and logs land on the shared volume under /mnt/shared/runs, which outlives the cluster: applying the job
# again (or KubeRay's retry, backoffLimit) resumes, every finished stage a cache hit. Point the entrypoint at
# another pipeline file for the full runs. rayClusterSpec matches cluster/raycluster.yaml (tests check this).
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: sqs-smoke
spec:
  entrypoint: sqs run /home/ray/sqs/pipelines/smoke.toml --root /mnt/shared/runs
  entrypointNumCpus: 0  # the driver only waits on its stage tasks
  runtimeEnvYAML: |
    env_vars:
      SQS_SCRATCH: /mnt/shared/scratch
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 3600
  activeDeadlineSeconds: 259200  # 3 days
  backoffLimit: 1  # one automatic retry; it resumes from the cache
  rayClusterSpec:
      rayVersion: "2.61.0"
      enableInTreeAutoscaling: true  # worker groups scale between minReplicas and maxReplicas with demand
      authOptions:
        mode: token
        secretName: sqs-ray-token  # key auth_token; KubeRay sets RAY_AUTH_MODE and RAY_AUTH_TOKEN in every Ray container
      headGroupSpec:
        rayStartParams:
          num-cpus: "0"  # the head schedules and runs the `sqs run` driver; stages run on workers
          dashboard-host: "0.0.0.0"
        template:
          spec:
            containers:
              - name: ray-head
                image: REGISTRY/sqs:0.1.0  # built from cluster/Dockerfile
                ports:
                  - {containerPort: 6379, name: gcs-server}
                  - {containerPort: 8265, name: dashboard}
                  - {containerPort: 10001, name: client}
                env:
                  - {name: SQS_SCRATCH, value: /mnt/shared/scratch}
                resources:
                  requests: {cpu: "4", memory: 16Gi}
                  limits: {cpu: "4", memory: 16Gi}
                volumeMounts:
                  - {name: shared, mountPath: /mnt/shared}
            volumes:
              - name: shared
                persistentVolumeClaim: {claimName: sqs-shared}
      workerGroupSpecs:
        - groupName: cpu  # ingest: one shard task per core
          replicas: 0
          minReplicas: 0
          maxReplicas: 8
          rayStartParams: {}
          template:
            spec:
              containers:
                - name: ray-worker
                  image: REGISTRY/sqs:0.1.0
                  env:
                    - {name: SQS_SCRATCH, value: /mnt/shared/scratch}
                  resources:
                    requests: {cpu: "16", memory: 64Gi}
                    limits: {cpu: "16", memory: 64Gi}
                  volumeMounts:
                    - {name: shared, mountPath: /mnt/shared}
                    - {name: dshm, mountPath: /dev/shm}
              volumes:
                - name: shared
                  persistentVolumeClaim: {claimName: sqs-shared}
                - name: dshm
                  emptyDir: {medium: Memory}
        - groupName: gpu  # pre-training and fine-tuning: one Ray Train worker per GPU
          replicas: 0
          minReplicas: 0
          maxReplicas: 4
          rayStartParams: {}
          template:
            spec:
              containers:
                - name: ray-worker
                  image: REGISTRY/sqs:0.1.0
                  env:
                    - {name: SQS_SCRATCH, value: /mnt/shared/scratch}
                  resources:
                    requests: {cpu: "8", memory: 64Gi, nvidia.com/gpu: "1"}
                    limits: {cpu: "8", memory: 64Gi, nvidia.com/gpu: "1"}
                  volumeMounts:
                    - {name: shared, mountPath: /mnt/shared}
                    - {name: dshm, mountPath: /dev/shm}
              tolerations:
                - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
              volumes:
                - name: shared
                  persistentVolumeClaim: {claimName: sqs-shared}
                - name: dshm
                  emptyDir: {medium: Memory}
