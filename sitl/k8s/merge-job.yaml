# The merge of sitl/k8s/compare-job.yaml's shards: reads /results/shard-*.json, writes
# /results/table.md and /results/table.csv. It fails, naming the missing shards and flights,
# if a shard is absent: rerun those indices (delete and re-apply the compare Job, or run
# the missing shard's pod by hand), then this.
apiVersion: batch/v1
kind: Job
metadata:
  name: tern-merge
spec:
  backoffLimit: 0
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: merge
          image: tern:local
          args: [compare, merge, /results, --md, /results/table.md, --csv, /results/table.csv]
          volumeMounts:
            - name: results
              mountPath: /results
      volumes:
        - name: results
          persistentVolumeClaim:
            claimName: tern-results
