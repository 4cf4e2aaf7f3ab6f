# powerbev evaluate on nuScenes val as a Kubernetes Indexed Job: 8 pods, pod i evaluates shard i
# of 8 (JOB_COMPLETION_INDEX, which Kubernetes sets in Indexed mode; --num-shards must equal
# .spec.completions). States go to a shared volume; merge with merge-job.yaml when this Job
# completes (kubectl wait --for=condition=complete job/powerbev-eval).
# Not run on a Kubernetes cluster in this project (there is none here): scripts/tests/
# test_deploy.py runs each pod's command and args from this file with JOB_COMPLETION_INDEX set
# (paths mapped to the shared case), then the merge Job's, and checks the report.
apiVersion: batch/v1
kind: Job
metadata:
  name: powerbev-eval
spec:
  completionMode: Indexed
  completions: 8
  parallelism: 8
  backoffLimitPerIndex: 2   # a failed shard is retried; --skip-existing resumes it
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: evaluate
          image: registry.example.com/powerbev:latest   # an image with /usr/local/bin/powerbev
          command: ["powerbev", "--threads", "8", "evaluate"]
          args:
            - --nuscenes=/data/nuscenes
            - --version=v1.0-trainval
            - --split=val
            - --weights=/data/checkpoints/powerbev.safetensors
            - --num-shards=8
            - --state=/states/shard-{shard}.json
            - --skip-existing
            - --json
          resources:
            requests: {cpu: "8", memory: 8Gi}
            limits: {cpu: "8", memory: 8Gi}
          volumeMounts:
            - {name: data, mountPath: /data, readOnly: true}
            - {name: states, mountPath: /states}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: nuscenes, readOnly: true}
        - name: states
          persistentVolumeClaim: {claimName: powerbev-eval-states}
