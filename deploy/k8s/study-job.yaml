# A study as a Kubernetes Indexed Job: pod I of `completions` N runs `fpv study --shard` (I from
# JOB_COMPLETION_INDEX, N from FPV_SHARD_COUNT, which must equal `completions`), i.e. cells
# I, I+N, ... of the plan, into one output folder on a ReadWriteMany volume. Demos are collected
# once (the first pod that needs a task takes a lock file in OUT/data, the others wait), and a
# restarted pod resumes its cells from their checkpoints. When the Job has completed, merge:
#
#   kubectl apply -f deploy/k8s/study-job.yaml
#   kubectl wait --for=condition=complete job/fpv-study --timeout=48h
#   kubectl run fpv-merge --rm -i --restart=Never --image=REGISTRY/fpvnet:latest \
#     --overrides='{"spec":{"volumes":[{"name":"runs","persistentVolumeClaim":{"claimName":"fpv-runs"}}],
#       "containers":[{"name":"m","image":"REGISTRY/fpvnet:latest","volumeMounts":[{"name":"runs","mountPath":"/runs"}],
#       "command":["fpv","study","--plan","studies/fusion.toml","--out","/runs/fusion","--merge"]}]}}'
#
# The image needs the `fpv` binary built with `make build` (feature sim), third_party/ (libmujoco,
# MiniLM) and studies/ + configs/ in its working directory; Mesa EGL for headless rendering.
apiVersion: batch/v1
kind: Job
metadata:
  name: fpv-study
spec:
  completionMode: Indexed
  completions: 10          # = the number of shards; keep FPV_SHARD_COUNT equal to it
  parallelism: 10
  backoffLimitPerIndex: 3  # a failed pod retries its own index (and resumes its checkpoints)
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: fpv
          image: REGISTRY/fpvnet:latest
          workingDir: /opt/fpvnet
          command: ["fpv", "study", "--plan", "studies/fusion.toml", "--out", "/runs/fusion", "--shard"]
          env:
            - name: FPV_SHARD_COUNT
              value: "10"
            - name: FPV_DEVICE
              value: "auto"
          resources:
            requests: { cpu: "2", memory: "8Gi" }
            limits: { memory: "16Gi" }
          volumeMounts:
            - name: runs
              mountPath: /runs
      volumes:
        - name: runs
          persistentVolumeClaim:
            claimName: fpv-runs   # ReadWriteMany, shared by every pod and the merge
