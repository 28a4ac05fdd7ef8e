# @package _global_
# The same components as Ray actors (docs/distributed.md): collectors writing into the data buffer
# actor(s), Bellman updaters filling the training buffer actor, the trainer in the driver publishing
# weights. Schedules in frames are the single-process ones, so curves compare across modes.
distributed:
  name: ray                   # placement: none (one process), ray (the same components as Ray actors)
  address: ""                 # Ray cluster: empty = start a local Ray instance; auto or host:port = join a running one
  num_cpus: null              # CPUs of the local instance started when address is empty (null: all of this machine's)
  collectors: 2               # collector actors, one env and one TorchRL Collector each
  bellman_updaters: 2         # Bellman updater actors computing CEM targets into the training buffer
  bellman_inflight: 2         # Bellman updates queued per updater (keeps each busy while the trainer steps)
  policy_sync_interval: 32    # gradient steps between publications of the policy to the collectors
  target_sync_interval: 1     # gradient steps between publications of the target critics to the Bellman updaters
  max_restarts: -1            # times Ray restarts a dead collector or Bellman updater (-1: no limit)
  threads: 1                  # torch threads in each collector and Bellman updater actor
  worker_logs: false          # forward the actors' stdout and stderr to the driver's terminal
  collector_resources:        # Ray resources of each collector actor
    num_cpus: auto            # CPUs reserved (fractions share a core); auto: the cluster's CPUs shared among the collectors and updaters, at most 1 each (0.5 with 2 + 2 on 2 cores)
    num_gpus: 0               # GPUs reserved (for other work on the node: collectors act on CPU)
  bellman_resources:          # Ray resources of each Bellman updater actor
    num_cpus: auto            # CPUs reserved (fractions share a core); auto: as collector_resources.num_cpus
    num_gpus: 0               # GPUs reserved (> 0: the updater computes its targets on CUDA)
  buffer_resources:           # Ray resources of each buffer actor (pinned to the driver's node for checkpoints)
    num_cpus: 0               # CPUs reserved (buffers mostly wait on requests)
collector:                  # acting under Ray: one env per collector actor
  num_envs: 1               # scale acting out with distributed.collectors instead (num_envs > 1 is refused here)
