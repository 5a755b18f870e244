# A Ray cluster on AWS for `cdreamer sweep` (Ray's cluster launcher). From the repo root:
#   ray up deploy/cluster.yaml                      # head node; workers come as trials need them
#   ray dashboard deploy/cluster.yaml &             # forwards the job API to localhost:8265
#   ray job submit --address http://localhost:8265 -- cdreamer sweep --preset minigrid3-cpu --seeds 0-9 --variants fifo,reservoir --ray-address auto --dir /shared/sweeps/minigrid3
#   ray rsync-down deploy/cluster.yaml /shared/sweeps/minigrid3 sweeps/   # run dirs and report
#   ray down deploy/cluster.yaml
# Each trial writes its run dir from the node it runs on, so --dir must be on storage every node
# mounts at the same path: /shared below (mount EFS there in initialization_commands).
cluster_name: cdreamer

max_workers: 20
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-west-2
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

# Every node runs Ray's image of the locked Ray and Python; GPU workers its CUDA variant.
docker:
  image: rayproject/ray:2.61.0-py311
  container_name: ray_container
  pull_before_run: true
  run_options:
    - --ulimit nofile=65536:65536
    - -v /shared:/shared

# The repo, without local venvs or runs; rsynced to every node.
file_mounts:
  ~/continual-dreamer: .
rsync_exclude:
  - .venv
  - .git
  - runs
  - sweeps
  - "**/__pycache__"

initialization_commands:
  - sudo mkdir -p /shared
  # - sudo mount -t nfs4 -o nfsvers=4.1 fs-XXXXXXXX.efs.us-west-2.amazonaws.com:/ /shared

# The lock pins torch==2.13.0; PyPI's default Linux build of it is CUDA, so CPU nodes take the
# CPU build (GPU workers override this with the default index below).
setup_commands:
  - pip install -q -c ~/continual-dreamer/constraints.txt --extra-index-url https://download.pytorch.org/whl/cpu -e ~/continual-dreamer'[agent]'

head_node_type: head
available_node_types:
  head:
    resources: {}
    node_config:
      InstanceType: m5.2xlarge
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200}
  cpu:
    min_workers: 0
    max_workers: 16
    resources: {CPU: 16}
    node_config:
      InstanceType: c5.4xlarge
  gpu:
    min_workers: 0
    max_workers: 4
    resources: {CPU: 8, GPU: 1}
    node_config:
      InstanceType: g5.2xlarge
    docker:
      worker_image: rayproject/ray:2.61.0-py311-gpu
    worker_setup_commands:
      - pip install -q -c ~/continual-dreamer/constraints.txt -e ~/continual-dreamer'[agent]'
