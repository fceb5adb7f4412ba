# Labelling a site as a sharded job on Kubernetes: plan once, run N workers as an Indexed Job,
# commit once. Every pod mounts the same lake folder (a ReadWriteMany volume: NFS, CephFS,
# EFS...); object storage is not built yet.
#
#   kubectl apply -f label-job.yaml -l step=plan
#   kubectl wait --for=condition=complete job/lts-plan-campus
#   kubectl apply -f label-job.yaml -l step=label
#   kubectl wait --for=condition=complete --timeout=12h job/lts-label-campus
#   kubectl apply -f label-job.yaml -l step=commit
#
# Worker I runs the tasks whose position modulo N is I (`--index $JOB_COMPLETION_INDEX
# --count N`); a retried pod rewrites only its own tasks' files and skips those already done.
# `lts commit` publishes every task's result in one commit of the labels table and refuses,
# naming them, while tasks are missing, so running it before the workers finish is harmless.
apiVersion: batch/v1
kind: Job
metadata:
  name: lts-plan-campus
  labels: { step: plan }
spec:
  backoffLimit: 2
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: plan
          image: lts:latest            # an image with the `lts` binary on PATH
          args: ["--lake", "/lake", "plan", "label", "--site", "campus",
                 "--tile-size", "50", "--out", "campus-relabel"]
          volumeMounts: [{ name: lake, mountPath: /lake }]
      volumes:
        - name: lake
          persistentVolumeClaim: { claimName: lts-lake }
---
apiVersion: batch/v1
kind: Job
metadata:
  name: lts-label-campus
  labels: { step: label }
spec:
  completionMode: Indexed
  completions: 8
  parallelism: 8
  backoffLimitPerIndex: 3
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: task
          image: lts:latest
          command: ["sh", "-c"]
          args:
            - exec lts --lake /lake task campus-relabel --index "$JOB_COMPLETION_INDEX" --count 8
          resources:
            requests: { cpu: "2", memory: 4Gi }
          volumeMounts: [{ name: lake, mountPath: /lake }]
      volumes:
        - name: lake
          persistentVolumeClaim: { claimName: lts-lake }
---
# Once the workers completed.
apiVersion: batch/v1
kind: Job
metadata:
  name: lts-commit-campus
  labels: { step: commit }
spec:
  backoffLimit: 6
  template:
    spec:
      restartPolicy: OnFailure
      containers:
        - name: commit
          image: lts:latest
          args: ["--lake", "/lake", "commit", "campus-relabel"]
          volumeMounts: [{ name: lake, mountPath: /lake }]
      volumes:
        - name: lake
          persistentVolumeClaim: { claimName: lts-lake }
