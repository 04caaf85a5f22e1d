# Meta-World's 50 v3 tasks (MT50, in its order) less the three whose experts do not succeed
# at the human pace (left out below, with why), 50 human-paced demonstrations and 10
# evaluation episodes per task, as the paper; everything else as MT10's config
# (metaworld_mt10.yaml), with twice its training steps for about five times its tasks. Each
# task's expert at this pace: recipes/metaworld_expert_success.py (docs/metaworld.md, "MT50").
seed: 0
out_dir: out/metaworld_mt50/${model.head}-${data.pace_model}-seed${seed}
progress: true

env:
  name: metaworld
  # left out, each 0 of 10 at this pace and 10 of 10 at the expert's own: handle-pull-v3 (the
  # cruise pace runs it out of Meta-World's 500 steps), peg-unplug-side-v3 (the gripper's lag),
  # shelf-place-v3 (not measured further)
  tasks: [assembly-v3, basketball-v3, bin-picking-v3, box-close-v3, button-press-topdown-v3,
          button-press-topdown-wall-v3, button-press-v3, button-press-wall-v3,
          coffee-button-v3, coffee-pull-v3, coffee-push-v3, dial-turn-v3, disassemble-v3,
          door-close-v3, door-lock-v3, door-open-v3, door-unlock-v3, hand-insert-v3,
          drawer-close-v3, drawer-open-v3, faucet-open-v3, faucet-close-v3, hammer-v3,
          handle-press-side-v3, handle-press-v3, handle-pull-side-v3, lever-pull-v3,
          pick-place-wall-v3, pick-out-of-hole-v3, pick-place-v3, plate-slide-v3,
          plate-slide-side-v3, plate-slide-back-v3, plate-slide-back-side-v3,
          peg-insert-side-v3, soccer-v3, stick-push-v3, stick-pull-v3, push-v3, push-wall-v3,
          push-back-v3, reach-v3, reach-wall-v3, sweep-into-v3, sweep-v3, window-open-v3,
          window-close-v3]

data:
  source: metaworld
  dir: out/metaworld_mt50/data-${data.pace_model}-${data.pace_min}
  num_demos: 50
  pace_model: human
  pace_min: 0.15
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
  ratio_detach: true
  error_space: unit
  average: 0.2
  follow: 0.2

train:
  steps: 20000
  batch_size: 256
  lr: 3.0e-4
  log_every: 200
  checkpoint_every: 2000

execution:
  window: null
  decay: 0.01
  ratio_rule: argmax
  ratio_quantile: 0.5
  max_speed_change: null

eval:
  episodes: 10
  seed: 1000
  max_steps: 500
