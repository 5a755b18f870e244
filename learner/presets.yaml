# A run's settings: `defaults`, then named presets applied left to right, then dotted
# overrides (`--set behavior.horizon=10`). A preset may only set keys that `defaults` has, and
# may start from others (`presets: [dreamerv3, tiny]`, applied first, in order).
# The learner reads the model/loss sections; `cdreamer train` reads `run`, `replay` and `eval`.
defaults:
  seed: 0
  method: ""               # a short label of the configuration for reports; "" derives one
  device: cpu              # cpu | cuda | cuda:N
  precision: float32       # float32 | bf16 (autocast on the device, CPU too)
  compile: none            # none | inductor: torch.compile the world-model and actor-critic losses (CPU or GPU;
                           # minutes of compiling first) | aot_eager: traced graphs, eager kernels (a quick check)
  algo: dreamerv2          # dreamerv2 | dreamerv3: the Dreamer learner, the run label's name for its loss
                           # settings below (the presets of these names set them; alone it changes no loss);
                           # impala | clear: the IMPALA learner (learner/impala.py), section `impala`
  batch_size: 16
  batch_length: 50
  train_ratio: 80.0        # replayed steps per inserted env step (paper: 16 x 50 per 10 steps)
  model:
    deter: 1024            # GRU units
    stoch: 32              # categorical latents ...
    classes: 32            # ... of this many classes
    units: 400             # dense hidden units
    layers: 4              # MLP layers of every head
    cnn_depth: 48
    hidden: 1024           # RSSM hidden width (DreamerV2's rssm.hidden; the size presets set their dense width)
    embed: 1024            # symbolic encoder output size
    grid_embed: 16         # embedding size per categorical grid cell value
    grid_values: 16        # grid cell values are 0 .. grid_values-1 (Minigrid ids < 11, MiniHack chars < 128)
    norm: true             # LayerNorm in MLPs and CNNs
    act: elu               # elu | silu
    unimix: 0.0            # uniform mix of the latent categoricals
    init: glorot_uniform   # weights: glorot_uniform (DreamerV2) | trunc_normal (DreamerV3) | torch; biases zero
    weight_decay: 1.0e-6   # every optimiser: w <- (1 - wd) w before each step (DreamerV2's; DreamerV3: 0)
  world_model:
    lr: 1.0e-4
    eps: 1.0e-5
    clip: 100.0
    kl: balance            # balance: kl_balance x dyn + (1 - kl_balance) x rep, free nats on the batch mean
                           # free_bits: kl_dyn x dyn + kl_rep x rep, free nats per step
    kl_scale: 1.0
    kl_balance: 0.8        # kl=balance
    kl_free: 0.0           # the free nats of either
    kl_dyn: 0.5            # kl=free_bits
    kl_rep: 0.1            # kl=free_bits
    recon: gaussian        # vector and image decoders: gaussian 0.5 x sum of squares (-log N(x; mean, 1)) | mse: sum of squares
    reward_head: mse       # mse (0.5 x squared error) | symlog_twohot (255 bins, zero-initialised output)
    reward_clip: tanh      # reward targets: tanh | identity
    reward_scale: 1.0
    cont_scale: 1.0
    recon_only: false      # only the decoder shapes the RSSM; no continue head
    head_inputs: deter_stoch  # what the reward and continue heads see: deter_stoch (the authors') | deter
  behavior:
    horizon: 15
    discount: 0.99
    lam: 0.95
    actor_lr: 8.0e-5
    critic_lr: 2.0e-4
    eps: 1.0e-5
    clip: 100.0
    entropy: 2.0e-3
    critic_head: mse        # mse | symlog_twohot, as world_model.reward_head
    critic_target: slow     # the critic that gives returns and baselines: slow (DreamerV2's target network) | fast (DreamerV3)
    slowreg: 0.0            # weight of the critic's loss towards the slow critic's prediction (DreamerV3: 1.0)
    returns: arrival        # arrival: R_t = r_t + c_t((1-lam) v_t+1 + lam R_t+1), the actor pairs R_t+1 with v_t (DreamerV2)
                            # next: R_t = r_t+1 + c_t+1((1-lam) v_t+1 + lam R_t+1), paired with v_t (DreamerV3); docs/learner.md
    slow_critic_every: 100  # updates between slow-critic updates
    slow_critic_mix: 1.0    # 1: hard copy (dreamerv2); 0.02: EMA (dreamerv3)
    return_norm: false      # divide advantages by max(1, P95 - P5) of returns (DreamerV3)
  plan2explore:
    enabled: false
    ensemble: 10
    layers: 4              # hidden layers of each ensemble member (DreamerV2's expl_head: 4 x 400)
    units: 400
    lr: 3.0e-4
    intrinsic: 0.9         # reward = intrinsic * r_i + extrinsic * r_e
    extrinsic: 0.9
    separate_policies: false  # true: a second actor-critic on the extrinsic reward for evaluation
  impala:                  # algo impala | clear: V-trace on unrolls of batch_length transitions (CORA's monobeast)
    replay_fraction: 0.0   # share of each batch replayed from the persistent table (CLEAR: 0.5)
    lr: 4.8e-4             # RMSprop, constant (monobeast decays it per task, which would tell it the boundaries)
    rms_alpha: 0.99
    rms_eps: 0.01
    clip: 40.0             # gradient norm
    entropy: 6.0e-4        # cost of the negative entropy
    baseline_cost: 0.5
    discount: 0.99
    reward_clip: true      # rewards clamped to [-1, 1], in the targets and as the network's input
    policy_cloning: 0.01   # CLEAR: KL(behaviour || current) on replayed steps
    value_cloning: 0.005   # CLEAR: squared distance to the stored value on replayed steps
    queue_steps: 100000    # capacity of the queue of fresh unrolls (checked to hold what the workers may lead by)
  l2:
    enabled: false         # task-aware baseline: lambda * ||theta - theta_prev_task||^2
    lam: 1.0
  learner:
    publish_every: 100     # updates between policy weight broadcasts
    checkpoint_every: 1000
    log_every: 100
    prefetch: 4
  run:
    tasks: [minigrid3]     # Gymnasium ids and/or sequence names (actors/envs.py TASK_SEQUENCES)
    steps_per_task: [750000]  # env steps of each task: one value for all, or one per task
    cycles: 1              # times the whole sequence is trained
    obs_mode: pixels       # pixels | symbolic
    time_limit: 100        # env steps per episode; hitting it is truncation
    actors: 2              # Ray actor workers
    envs_per_actor: 4      # environments each worker steps, batched through one policy call
    chunk_steps: 25        # env steps per worker call; weights and task change between calls
    lockstep: false        # true: workers, learner and evaluator take turns in a fixed order, so a seed's run repeats exactly
    worker_recovery_s: 300.0  # a worker dead this long without finishing a call fails the run
    max_lead: 1000         # env steps the actors may run ahead of the learner's train ratio (>= batch_size x batch_length / train_ratio, checked)
    actor_cpus: 0.5        # Ray resources of each worker ...
    learner_cpus: 1.0      # ... and of the learner (its torch threads)
    learner_threads: 0     # the learner's torch threads (<= 256); 0: learner_cpus rounded down, at least 1 (lockstep may take every core: the workers wait while it trains)
    learner_gpus: 0.0
  replay:
    capacity_steps: 2000000
    admission: fifo        # fifo | reservoir | coverage | random-evict
    sampling: uniform      # uniform | recent | reward | uncertainty
    prefill: 10000         # env steps of random acting before the first update
    fsync: true            # fsync every stored episode (off: faster, lost on power failure)
  eval:
    every: 10000           # env steps between evaluations of every task
    episodes: 10           # episodes per task (greedy policy, fixed seeds, own envs)

# Loss details (sizes come from the size presets below).
dreamerv2:
  algo: dreamerv2
  batch_length: 50

dreamerv3:
  algo: dreamerv3
  batch_length: 64
  model: {act: silu, unimix: 0.01, init: trunc_normal, weight_decay: 0.0}
  world_model: {kl: free_bits, kl_free: 1.0, recon: mse, reward_head: symlog_twohot,
                reward_clip: identity, lr: 1.0e-4, eps: 1.0e-8, clip: 1000.0}
  behavior:
    critic_head: symlog_twohot
    critic_target: fast
    slowreg: 1.0
    returns: next
    discount: 0.997
    actor_lr: 3.0e-5
    critic_lr: 3.0e-5
    eps: 1.0e-5
    entropy: 3.0e-4
    slow_critic_every: 1
    slow_critic_mix: 0.02
    return_norm: true

# The paper's baselines on the same workers and replay server (learner/impala.py): IMPALA learns
# each fresh unroll once from a queue; CLEAR replays as many from a reservoir of episodes.
# train_ratio is what that makes of it (replayed steps per env step), prefill none.
impala:
  algo: impala
  batch_size: 8
  batch_length: 20
  train_ratio: 1.0
  replay: {prefill: 0}
  # an update here is 160 env steps, where a Dreamer update is 8: weights to the workers after
  # every one (they take them at the driver's next poll), a checkpoint every 4k env steps
  learner: {publish_every: 1, log_every: 20, checkpoint_every: 25}
clear:
  presets: [impala]
  algo: clear
  batch_size: 16           # 8 fresh + 8 replayed unrolls (CORA's batch_replay_ratio 1)
  train_ratio: 2.0
  impala: {replay_fraction: 0.5}
  replay: {admission: reservoir}

# Sizes. XS/S/M have DreamerV3's GRU, dense and CNN widths (all 32 x 32 latents).
tiny:
  batch_size: 4
  batch_length: 16
  model: {deter: 128, hidden: 128, units: 128, layers: 2, cnn_depth: 8, embed: 128, grid_embed: 8}
  plan2explore: {layers: 2, units: 128}
XS:
  model: {deter: 256, hidden: 256, units: 256, layers: 1, cnn_depth: 24, embed: 256}
S:
  model: {deter: 512, hidden: 512, units: 512, layers: 2, cnn_depth: 32, embed: 512}
M:
  model: {deter: 1024, hidden: 640, units: 640, layers: 3, cnn_depth: 48, embed: 640}

# The paper's MiniHack settings (LayerNorm everywhere was already the default).
minihack:
  behavior: {actor_lr: 1.0e-4, critic_lr: 1.0e-4}

# Plan2Explore as the paper ran it: decoder-only world-model gradients.
p2e:  # the authors' MiniHack Plan2Explore runs: decoder-only world-model gradients, one policy
  plan2explore: {enabled: true}
  world_model: {recon_only: true}
p2e-minigrid:  # their Minigrid runs (--rssm_full_recon --sep_exp_eval_policies)
  presets: [p2e]
  world_model: {recon_only: false}
  plan2explore: {separate_policies: true}

# The paper's task sequences (DreamerV2 settings are the defaults). Add `p2e` for Plan2Explore
# and `--set replay.admission=reservoir` (etc.) for a replay strategy.
minigrid3:  # the authors' train_minigrid.py: entropy 3e-3, no LayerNorm outside the GRU
  model: {norm: false}
  behavior: {entropy: 3.0e-3}
  run: {tasks: [minigrid3], steps_per_task: [750000], obs_mode: pixels}
  replay: {capacity_steps: 2000000}
  eval: {every: 10000}
minihack4:
  behavior: {actor_lr: 1.0e-4, critic_lr: 1.0e-4}
  run: {tasks: [minihack4], steps_per_task: [1000000], obs_mode: pixels}
  replay: {capacity_steps: 1000000}
  eval: {every: 50000}
minihack8:
  behavior: {actor_lr: 1.0e-4, critic_lr: 1.0e-4}
  run: {tasks: [minihack8], steps_per_task: [1000000], obs_mode: pixels}
  replay: {capacity_steps: 2000000}
  eval: {every: 50000}

# CPU scale for 2 cores: symbolic observations, the tiny model, small budgets. minigrid3-cpu
# takes about an hour per run in lockstep with two runs side by side on 2 cores (15k updates of
# 4 x 16 at 4-7/s); the smallest variant of
# each task (random success in its own time limit: 8 % DoorKey-5x5, 20 % / 8 % the two crossings).
# DoorKey gets 50k steps: its reward is found after ~4.5k updates (36-40k steps at ratio 8); the
# crossings 35k each (in 20k a reservoir buffer held too little of them to learn them in their
# phase). Entropy 3e-3 as in the authors' Minigrid runs (1e-3 left the actor at 0.3-0.4 nats
# after DoorKey: SimpleCrossing stayed at 0.4-0.8 in its phase). DreamerV3's loss details
# (zero-initialised reward and critic: DreamerV2's MSE heads made up values the actor chased,
# greedy success fell below random); capacity 20k, below one crossing's steps, so FIFO holds
# no DoorKey data for the last 50k steps.
minigrid3-cpu:
  presets: [dreamerv3, tiny]
  batch_length: 16
  model: {stoch: 16, classes: 16}
  world_model: {lr: 3.0e-4}
  behavior: {discount: 0.99, actor_lr: 1.0e-4, critic_lr: 1.0e-4, entropy: 3.0e-3}
  train_ratio: 8.0
  run: {tasks: [MiniGrid-DoorKey-5x5-v0, MiniGrid-SimpleCrossingS5N1, MiniGrid-LavaCrossingS5N1],
        steps_per_task: [50000, 35000, 35000], obs_mode: symbolic, envs_per_actor: 4,
        time_limit: 250}
  replay: {capacity_steps: 20000, prefill: 1000, fsync: false}
  eval: {every: 5000, episodes: 10}
# minihack4-cpu: rooms, then rivers, in the paper's order (not its four tasks), symbolic (9 x 9
# crops of character < 128 and colour < 16), minigrid3-cpu's model and loss settings. Rooms: the
# fixed-goal Room-5x5 and Room-15x15: in the paper's Room-Random and Room-Trap the goal moves
# every episode, and this model's latents did not learn to draw it in 7.2k updates (40 min).
# The rivers are ours, MiniHack's River-Narrow shrunk to 10 x 5, alone and with a monster
# (actors.envs.SMALL_RIVERS): the paper's 25 x 7 rivers were not learned in 50k steps alone.
# Alone, the rooms are learned from 10k / 30k steps, the small rivers reach 0.7 / 0.5 at 50k.
# Reward and continue from deter (head_inputs): NLE blanks the frame of the winning step. Time
# limit 100, the authors'. Capacity a quarter of the env steps, as the paper's 1M of 4M.
# docs/results/minihack-tasks.
minihack4-cpu:
  presets: [dreamerv3, tiny]
  batch_length: 16
  model: {stoch: 16, classes: 16, grid_values: 128}
  world_model: {lr: 3.0e-4, head_inputs: deter}
  behavior: {discount: 0.99, actor_lr: 1.0e-4, critic_lr: 1.0e-4, entropy: 3.0e-3}
  train_ratio: 8.0
  run: {tasks: [MiniHack-Room-5x5-v0, MiniHack-Room-15x15-v0, MiniHack-River-Narrow-10x5,
                MiniHack-River-Narrow-Monster-10x5],
        steps_per_task: [20000, 40000, 60000, 60000], obs_mode: symbolic, envs_per_actor: 4,
        time_limit: 100}
  replay: {capacity_steps: 45000, prefill: 1000, fsync: false}
  eval: {every: 10000, episodes: 10}
