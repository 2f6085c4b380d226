# A long-lived KubeRay cluster (KubeRay >= 1.5.1, ray.io/v1) for interactive use and repeated submissions:
#   kubectl create secret generic sqs-ray-token --from-literal=auth_token=$(openssl rand -hex 32)
#   kubectl apply -f cluster/pvc.yaml -f cluster/raycluster.yaml
#   kubectl port-forward svc/sqs-head-svc 8265:8265 &
#   cluster/submit.sh --k8s-secret sqs-ray-token pipelines/<file>.toml --root /mnt/shared/runs
# Stage outputs go to the shared volume (cluster/pvc.yaml); `--root s3://BUCKET/runs` works too, with
# SQS_SCRATCH left on the volume (ingest's shard tasks on several pods write into one folder).
# Put the digest of your pushed image (cluster/README.md, "Images by digest") where the all-zero placeholder is.
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: sqs
spec:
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
        securityContext: {runAsNonRoot: true, runAsUser: 1000, runAsGroup: 100, fsGroup: 100}  # the image's `ray` user, group `users`
        containers:
          - name: ray-head
            image: REGISTRY/sqs@sha256:0000000000000000000000000000000000000000000000000000000000000000  # cluster/README.md: pin by digest
            securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
            ports:  # the GCS and the dashboard (job submission); no Ray Client port (10001): nothing here uses it
              - {containerPort: 6379, name: gcs-server}
              - {containerPort: 8265, name: dashboard}
            env:
              - {name: SQS_SCRATCH, value: /mnt/shared/scratch}
              - {name: SQS_WORKER_RESOURCE, value: sqs_worker}  # the driver asks it before any worker has started
            resources:
              requests: {cpu: "4", memory: 16Gi}
              limits: {cpu: "4", memory: 16Gi}
            volumeMounts:
              - {name: shared, mountPath: /mnt/shared}
        volumes:
          - name: shared
            persistentVolumeClaim: {claimName: sqs-shared}
  # Workers advertise `sqs_worker`, which stage tasks that ask no CPU (ingest, export, the Ray Train launchers)
  # ask for, so those never land on the head (sqs/pipeline/resources.py).
  workerGroupSpecs:
    - groupName: cpu  # ingest: one shard task per core
      replicas: 0
      minReplicas: 0
      maxReplicas: 8
      rayStartParams:
        resources: '"{\"sqs_worker\": 1000}"'
      template:
        spec:
          securityContext: {runAsNonRoot: true, runAsUser: 1000, runAsGroup: 100, fsGroup: 100}
          containers:
            - name: ray-worker
              image: REGISTRY/sqs@sha256:0000000000000000000000000000000000000000000000000000000000000000
              securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
              env:
                - {name: SQS_SCRATCH, value: /mnt/shared/scratch}
                - {name: SQS_WORKER_RESOURCE, value: sqs_worker}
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
    # Pre-training and fine-tuning: one Ray Train worker per GPU pod. The nuScenes pipelines train on 8 GPUs
    # (num_workers = 8, 4 CPUs each): 8 pods hold one run, 16 let the scratch and sqs branches train side by side.
    - groupName: gpu
      replicas: 0
      minReplicas: 0
      maxReplicas: 16
      rayStartParams:
        resources: '"{\"sqs_worker\": 1000}"'
      template:
        spec:
          securityContext: {runAsNonRoot: true, runAsUser: 1000, runAsGroup: 100, fsGroup: 100}
          containers:
            - name: ray-worker
              image: REGISTRY/sqs@sha256:0000000000000000000000000000000000000000000000000000000000000000
              securityContext: {allowPrivilegeEscalation: false, capabilities: {drop: [ALL]}}
              env:
                - {name: SQS_SCRATCH, value: /mnt/shared/scratch}
                - {name: SQS_WORKER_RESOURCE, value: sqs_worker}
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
