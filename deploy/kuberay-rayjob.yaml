# `cdreamer sweep` as a KubeRay RayJob: KubeRay starts the cluster, runs the entrypoint on it and
# tears it down. Needs the KubeRay operator (ray.io/v1) and a ReadWriteMany PVC `cdreamer-runs`
# (NFS, EFS, Filestore, ...): every trial writes its run dir from the pod it runs on.
#   kubectl apply -f deploy/kuberay-rayjob.yaml
#   kubectl get rayjob cdreamer-sweep           # status
#   kubectl logs -f job/cdreamer-sweep          # the sweep's output; run dirs land on the PVC
#
# IMAGE: replace ghcr.io/YOUR_ORG/continual-dreamer:ray2.61.0-py311 with an image of Ray's base
# and this repo, built from the repo root with the lines below (the GPU group's image: base tag
# 2.61.0-py311-gpu and no CPU --extra-index-url, so pip takes torch's CUDA build):
#   FROM rayproject/ray:2.61.0-py311            # keep .venv, runs/ and sweeps/ out of the context
#   COPY --chown=ray . /home/ray/continual-dreamer
#   RUN pip install --no-cache-dir -c /home/ray/continual-dreamer/constraints.txt \
#         --extra-index-url https://download.pytorch.org/whl/cpu -e "/home/ray/continual-dreamer[agent]"
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: cdreamer-sweep
spec:
  entrypoint: cdreamer sweep --preset minigrid3-cpu --seeds 0-9 --variants fifo,reservoir --single-task-refs --ray-address auto --dir /runs/sweeps/minigrid3 --no-progress
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  rayClusterSpec:
    rayVersion: "2.61.0"
    enableInTreeAutoscaling: true  # worker groups grow (to maxReplicas) as trials queue
    headGroupSpec:
      rayStartParams: {}
      template:
        spec:
          containers:
            - name: ray-head
              image: ghcr.io/YOUR_ORG/continual-dreamer:ray2.61.0-py311
              resources:
                requests: {cpu: "2", memory: 8Gi}
                limits: {cpu: "2", memory: 8Gi}
              volumeMounts:
                - {name: runs, mountPath: /runs}
          volumes:
            - name: runs
              persistentVolumeClaim: {claimName: cdreamer-runs}
    workerGroupSpecs:
      - groupName: cpu
        replicas: 4
        minReplicas: 0
        maxReplicas: 16
        rayStartParams: {}
        template:
          spec:
            containers:
              - name: ray-worker
                image: ghcr.io/YOUR_ORG/continual-dreamer:ray2.61.0-py311
                resources:
                  requests: {cpu: "8", memory: 16Gi}
                  limits: {cpu: "8", memory: 16Gi}
                volumeMounts:
                  - {name: runs, mountPath: /runs}
            volumes:
              - name: runs
                persistentVolumeClaim: {claimName: cdreamer-runs}
      - groupName: gpu
        replicas: 0
        minReplicas: 0
        maxReplicas: 4
        rayStartParams: {}
        template:
          spec:
            containers:
              - name: ray-worker
                image: ghcr.io/YOUR_ORG/continual-dreamer:ray2.61.0-py311-gpu
                resources:
                  requests: {cpu: "8", memory: 32Gi, nvidia.com/gpu: "1"}
                  limits: {cpu: "8", memory: 32Gi, nvidia.com/gpu: "1"}
                volumeMounts:
                  - {name: runs, mountPath: /runs}
            volumes:
              - name: runs
                persistentVolumeClaim: {claimName: cdreamer-runs}
