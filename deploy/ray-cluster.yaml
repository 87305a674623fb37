# A Ray cluster on real machines, for builds bigger than one compose host can take
# (deploy/README.md: about 8 nodes of 8 cores for a 10,000-photo mall).
#
#   ray up deploy/ray-cluster.yaml        # from a machine that reaches the nodes by SSH
#   ray down deploy/ray-cluster.yaml
#
# Then point the Celery workers at it: RAY_ADDRESS=<head_ip>:6379 (pipeline/parallel.py
# joins an existing cluster when RAY_ADDRESS is set). A worker host must itself be a Ray
# node to drive jobs: run `ray start --address=<head_ip>:6379 --num-cpus=0` there first,
# as docker-compose.yml does.
#
# Every node runs the worker image (deploy/worker.Dockerfile): Ray tasks unpickle
# pipeline code and call pycolmap. Ray tasks read a job's photos from the object store by
# key (contracts/photos.py; deploy/README.md, "No shared filesystem"), so every node needs
# to reach the S3 server and nothing else in common: /scratch below is each node's own
# local disk, never a shared filesystem.
cluster_name: indoornav

provider:
  type: local
  head_ip: 10.0.0.10
  worker_ips: [10.0.0.11, 10.0.0.12, 10.0.0.13, 10.0.0.14, 10.0.0.15, 10.0.0.16, 10.0.0.17, 10.0.0.18]

auth:
  ssh_user: indoornav
  ssh_private_key: ~/.ssh/id_ed25519

docker:
  image: indoornav-worker:latest
  container_name: indoornav_ray
  pull_before_run: true
  run_options:
    - --shm-size=8g
    - --ulimit nofile=65536:65536
    - -v /mnt/indoornav-scratch:/scratch  # this node's local disk
    - -e RAY_AUTH_MODE=disabled
    - -e RAY_USAGE_STATS_ENABLED=0

# With the local provider every listed worker IP is started and kept.
min_workers: 8
max_workers: 8
upscaling_speed: 1.0
idle_timeout_minutes: 10

file_mounts: {}
initialization_commands: []
setup_commands: []
head_setup_commands: []
worker_setup_commands: []

# The head schedules but takes no tasks (--num-cpus=0): the mapper and database writes run
# on the Celery worker hosts, and a saturated head would slow every scheduling decision.
head_start_ray_commands:
  - ray stop
  - >-
    ray start --head --port=6379 --num-cpus=0 --object-manager-port=8076
    --autoscaling-config=~/ray_bootstrap_config.yaml
    --dashboard-host=0.0.0.0 --disable-usage-stats

# One Ray CPU per core: each feature or matching task is single-threaded
# (OMP_NUM_THREADS=1 in the image, and pipeline/parallel.py sets it for its tasks).
worker_start_ray_commands:
  - ray stop
  - >-
    ray start --address=$RAY_HEAD_IP:6379 --object-manager-port=8076
    --object-store-memory=4000000000 --disable-usage-stats
