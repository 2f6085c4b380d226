# The shared volume of the KubeRay cluster: the run root (/mnt/shared/runs), the scratch folder stages share
# (/mnt/shared/scratch) and the datasets (/mnt/shared/data). ReadWriteMany, so every Ray pod mounts it: use a
# storage class that offers it (EFS, Filestore, Azure Files, CephFS, NFS).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: sqs-shared
spec:
  accessModes: [ReadWriteMany]
  storageClassName: efs-sc  # replace with your cluster's RWX class
  resources:
    requests:
      storage: 2Ti
