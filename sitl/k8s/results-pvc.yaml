# Where the shards and the merged table go: one volume every task of the sweep writes to
# (ReadWriteMany, so that tasks on several nodes can; on one node ReadWriteOnce will do).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: tern-results
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 1Gi
