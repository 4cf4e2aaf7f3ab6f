# Merges the shard states of evaluate-job.yaml into one run's report (the pod fails, exit 2,
# with the reason in its log if a shard is missing, unfinished, or of other weights/config).
# Not run in this project (no Kubernetes cluster here).
apiVersion: batch/v1
kind: Job
metadata:
  name: powerbev-eval-merge
spec:
  backoffLimit: 0
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: merge
          image: registry.example.com/powerbev:latest
          command: ["sh", "-c", "powerbev evaluate --merge /states/shard-*.json --json > /states/report.json && cat /states/report.json"]
          volumeMounts:
            - {name: states, mountPath: /states}
      volumes:
        - name: states
          persistentVolumeClaim: {claimName: powerbev-eval-states}
