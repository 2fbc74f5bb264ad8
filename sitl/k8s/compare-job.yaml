# A `tern compare` sweep as an Indexed Job: pod K flies shard K/8 of the matrix and writes
# /results/shard-K.json. The matrix is the container's arguments; keep the 8 in
# `completions` and in `--shard` equal. Then, once it is complete, merge-job.yaml:
#
#   kubectl apply -f sitl/k8s/results-pvc.yaml -f sitl/k8s/compare-job.yaml
#   kubectl wait --for=condition=complete --timeout=1h job/tern-compare
#   kubectl apply -f sitl/k8s/merge-job.yaml
#
# The image is the project's (docker/build.sh builds tern:local; push it where the cluster
# pulls from and name it here).
apiVersion: batch/v1
kind: Job
metadata:
  name: tern-compare
spec:
  completions: 8
  parallelism: 8
  completionMode: Indexed
  backoffLimitPerIndex: 2
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: shard
          image: tern:local
          env:
            - name: SHARD
              valueFrom:
                fieldRef:
                  fieldPath: metadata.annotations['batch.kubernetes.io/job-completion-index']
          args:
            - compare
            - --scenario
            - /scenarios/paper-1.toml
            - --scenario
            - /scenarios/paper-2.toml
            - --estimators
            - pf,ekf,ekf_gated
            - --noise
            - gaussian,outliers
            - --seeds
            - "100"
            - --sensor-hz
            - "10"
            - --shard
            - $(SHARD)/8
            - --out
            - /results/shard-$(SHARD).json
          resources:
            requests:
              cpu: "1"
              memory: 256Mi
          volumeMounts:
            - name: results
              mountPath: /results
      volumes:
        - name: results
          persistentVolumeClaim:
            claimName: tern-results
