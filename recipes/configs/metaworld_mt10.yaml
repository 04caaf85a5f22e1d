# The full benchmark: MT10, 50 human-paced demonstrations per task, 10 episodes per task.
# Run once per training seed (seed=0, 1, 2) and head (model.head=mlp | flow | diffusion: the
# generative two compare their noise or velocity errors at unit speed too); for the
# experts' own speed add data.pace_model=none data.pace_min=1.0. The filed results are in
# docs/frontier.md, "MT10 (three training seeds)".
seed: 0
out_dir: out/metaworld_mt10/${model.head}-${data.pace_model}-seed${seed}
progress: true

env:
  name: metaworld       # the simulator that evaluates: metaworld | aloha | none
  tasks: [reach-v3, push-v3, pick-place-v3, door-open-v3, drawer-open-v3, drawer-close-v3,
          button-press-topdown-v3, peg-insert-side-v3, window-open-v3, window-close-v3]

data:
  source: metaworld     # metaworld | aloha (scripted experts) | imported (data.dir as is)
  dir: out/metaworld_mt10/data-${data.pace_model}-${data.pace_min}
  num_demos: 50
  pace_model: human      # none | random | contact | human
  pace_min: 0.15         # the pace near contact (human, contact) or the lowest (random)
  max_steps: 500

model:
  head: mlp
  horizon: 16
  num_steps: 10
  hidden: 512
  feature_dim: 512
  trunk_cells: [512, 512]

autospeed:
  ratios: [0.8, 1.0, 1.2, 1.4, 1.6, 1.8, 2.0, 2.2]
  w: 0.0
  ratio_coef: 1.0
  ratio_detach: true     # the ratio head reads the features without reshaping them (docs/metaworld.md)
  error_space: unit      # Meta-World's xyz are delta dims: compare them at unit speed
  average: 0.2
  follow: 0.2

train:
  steps: 10000
  batch_size: 256
  lr: 3.0e-4
  log_every: 200
  checkpoint_every: 2000

execution:
  window: null           # control steps of chunks aggregated (null: all that cover; 1: newest only)
  decay: 0.01
  ratio_rule: argmax     # argmax (the paper's) | expected | quantile (ratio_quantile)
  ratio_quantile: 0.5
  max_speed_change: null # NTA's bound on the executed speed's change per step (null: none)

eval:
  episodes: 10
  seed: 1000
  max_steps: 500
