# neuraloc: a building mapped as independent jobs on Kubernetes.
#
# Three objects on one ReadWriteMany volume (`neuraloc-storage`) that holds:
#   /storage/data/building   the dataset (any format `neuraloc map` reads)
#   /storage/models          the XFeat and DeepLab weights
#   /storage/run.toml        the run's config (set features.cache_dir = "/storage/cache")
#   /storage/maps            the output: building.nlmap and, while it is built, building.nlmap.parts/
#
# Apply with run.sh, which waits for each step and sets the Indexed Job's completions to the
# plan's submap count (the ${SUBMAPS} placeholder). Each object is selected by its name.
---
apiVersion: batch/v1
kind: Job
metadata:
  name: neuraloc-plan
spec:
  backoffLimit: 2
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: plan
          image: neuraloc:latest
          args: ["map", "/storage/data/building", "--out", "/storage/maps/building.nlmap",
                 "--config", "/storage/run.toml", "--plan"]
          env:
            - { name: NEURALOC_MODELS, value: /storage/models }
          resources:
            requests: { cpu: "4", memory: 4Gi }
          volumeMounts:
            - { name: storage, mountPath: /storage }
      volumes:
        - name: storage
          persistentVolumeClaim: { claimName: neuraloc-storage }
---
# One pod per submap: Kubernetes gives each its index in JOB_COMPLETION_INDEX. A pod that is
# evicted or fails is retried (backoffLimitPerIndex) and resumes from its checkpoint on the
# shared volume; a finished part is kept, so a retry of a finished index is a no-op.
apiVersion: batch/v1
kind: Job
metadata:
  name: neuraloc-submaps
spec:
  completionMode: Indexed
  completions: ${SUBMAPS}
  parallelism: 8
  backoffLimitPerIndex: 3
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: submap
          image: neuraloc:latest
          command: ["sh", "-c"]
          args:
            - exec neuraloc map /storage/data/building --out /storage/maps/building.nlmap
              --config /storage/run.toml --submap "$JOB_COMPLETION_INDEX"
          env:
            - { name: NEURALOC_MODELS, value: /storage/models }
          resources:
            requests: { cpu: "2", memory: 2Gi }
            limits: { memory: 4Gi }
          volumeMounts:
            - { name: storage, mountPath: /storage }
      volumes:
        - name: storage
          persistentVolumeClaim: { claimName: neuraloc-storage }
---
apiVersion: batch/v1
kind: Job
metadata:
  name: neuraloc-merge
spec:
  backoffLimit: 2
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: merge
          image: neuraloc:latest
          args: ["map", "/storage/data/building", "--out", "/storage/maps/building.nlmap",
                 "--config", "/storage/run.toml", "--merge"]
          env:
            - { name: NEURALOC_MODELS, value: /storage/models }
          resources:
            requests: { cpu: "1", memory: 2Gi }
          volumeMounts:
            - { name: storage, mountPath: /storage }
      volumes:
        - name: storage
          persistentVolumeClaim: { claimName: neuraloc-storage }
