seed: 0
method: fifo
device: cpu
precision: float32
compile: none
algo: dreamerv3
batch_size: 4
batch_length: 16
train_ratio: 8.0
model:
  deter: 128
  stoch: 16
  classes: 16
  units: 128
  layers: 2
  cnn_depth: 8
  hidden: 128
  embed: 128
  grid_embed: 8
  grid_values: 128
  norm: true
  act: silu
  unimix: 0.01
  init: trunc_normal
  weight_decay: 0.0
world_model:
  lr: 0.0003
  eps: 1.0e-08
  clip: 1000.0
  kl: free_bits
  kl_scale: 1.0
  kl_balance: 0.8
  kl_free: 1.0
  kl_dyn: 0.5
  kl_rep: 0.1
  recon: mse
  reward_head: symlog_twohot
  reward_clip: identity
  reward_scale: 1.0
  cont_scale: 1.0
  recon_only: false
  head_inputs: deter
behavior:
  horizon: 15
  discount: 0.99
  lam: 0.95
  actor_lr: 0.0001
  critic_lr: 0.0001
  eps: 1.0e-05
  clip: 100.0
  entropy: 0.003
  critic_head: symlog_twohot
  critic_target: fast
  slowreg: 1.0
  returns: next
  slow_critic_every: 1
  slow_critic_mix: 0.02
  return_norm: true
plan2explore:
  enabled: false
  ensemble: 10
  layers: 2
  units: 128
  lr: 0.0003
  intrinsic: 0.9
  extrinsic: 0.9
  separate_policies: false
impala:
  replay_fraction: 0.0
  lr: 0.00048
  rms_alpha: 0.99
  rms_eps: 0.01
  clip: 40.0
  entropy: 0.0006
  baseline_cost: 0.5
  discount: 0.99
  reward_clip: true
  policy_cloning: 0.01
  value_cloning: 0.005
  queue_steps: 100000
l2:
  enabled: false
  lam: 1.0
learner:
  publish_every: 100
  checkpoint_every: 1000
  log_every: 100
  prefetch: 4
run:
  tasks:
  - MiniHack-Room-5x5-v0
  - MiniHack-Room-15x15-v0
  - MiniHack-River-Narrow-10x5
  - MiniHack-River-Narrow-Monster-10x5
  steps_per_task:
  - 20000
  - 40000
  - 60000
  - 60000
  cycles: 1
  obs_mode: symbolic
  time_limit: 100
  actors: 2
  envs_per_actor: 4
  chunk_steps: 25
  lockstep: true
  worker_recovery_s: 300.0
  max_lead: 1000
  actor_cpus: 0.5
  learner_cpus: 1.0
  learner_threads: 0
  learner_gpus: 0.0
replay:
  capacity_steps: 45000
  admission: fifo
  sampling: uniform
  prefill: 1000
  fsync: false
eval:
  every: 10000
  episodes: 10
