# The main job (`make demo`): a few MT10 tasks with human-paced demonstrations, the MLP head,
# vanilla (ACT-style temporal ensembling) against AutoSpeed (NTA). Within 15 minutes on 2 cores.
seed: 0
out_dir: out/metaworld_quick
progress: true

env:
  name: metaworld       # the simulator that evaluates: metaworld | aloha | none
  tasks: [reach-v3, drawer-close-v3, button-press-topdown-v3, window-open-v3]

data:
  source: metaworld     # metaworld | aloha (scripted experts) | imported (data.dir as is)
  dir: ${out_dir}/data
  num_demos: 20          # per task
  pace_model: human      # none | random | contact | human
  pace_min: 0.15         # the pace near contact (human, contact) or the lowest (random)
  max_steps: 500

model:
  head: mlp              # mlp | diffusion | flow
  horizon: 16
  num_steps: 10          # sampling steps of a generative head
  hidden: 256
  feature_dim: 256
  trunk_cells: [256]

autospeed:
  # up to 4x, candidates past the action bounds selectable (clipped by the env, as the
  # constant speed-up's targets are): the bounds, not the cost, held the paper's set
  # (0.8-2.2, out_of_bounds: infeasible) slow here (docs/frontier.md, "make demo's setup")
  ratios: [0.8, 1.0, 1.2, 1.4, 1.6, 1.8, 2.0, 2.2, 2.4, 2.6, 2.8, 3.0, 3.2, 3.4, 3.6, 3.8, 4.0]
  out_of_bounds: allow
  w: 0.0
  ratio_coef: 1.0
  ratio_detach: true     # the ratio head reads the features without reshaping them (docs/metaworld.md)
  error_space: unit      # Meta-World's xyz are delta dims: compare them at unit speed
  average: 0.2           # three-stage schedule, generative heads only
  follow: 0.2

train:
  steps: 3000
  batch_size: 256
  lr: 3.0e-4
  log_every: 100
  checkpoint_every: 1000

execution:
  window: null           # control steps of chunks aggregated (null: all that cover; 1: newest only)
  decay: 0.01            # ACT's m in exp(-m i)
  ratio_rule: argmax     # argmax (the paper's) | expected | quantile (ratio_quantile)
  ratio_quantile: 0.5
  max_speed_change: null # NTA's bound on the executed speed's change per step (null: none)

eval:
  episodes: 10           # per task
  seed: 1000
  max_steps: 500
