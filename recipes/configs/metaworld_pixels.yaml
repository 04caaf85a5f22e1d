# make demo's comparison on pixels as BAKU sees Meta-World: the corner2 camera at 84 x 84,
# rendered at full quality, through a ResNet-18, with the hand, gripper and goal of the state
# (the objects' poses are left to the image). Sized for a GPU: on 2 CPU cores its training
# alone would take about a day per method (estimated from benchmarks/vision.py's 0.78
# ResNet-18 steps/s at batch 64; this config's 20 000 steps are at batch 256), and it has not
# been run. metaworld_pixels_cpu.yaml is its CPU-sized variant.
seed: 0
out_dir: out/metaworld_pixels
progress: true

env:
  name: metaworld
  tasks: [reach-v3, drawer-close-v3, button-press-topdown-v3, window-open-v3]

data:
  source: metaworld
  dir: ${out_dir}/data
  num_demos: 50          # per task
  pace_model: human
  pace_min: 0.15
  max_steps: 500
  cameras: [corner2]
  image_size: [84, 84]   # BAKU's Meta-World size
  render_quality: full   # full | fast

model:
  head: mlp
  horizon: 16
  hidden: 256
  feature_dim: 256
  trunk_cells: [256]
  # the hand and gripper (0:4) and the goal (36:39); the objects' poses are left to the image
  observation_ranges: [[0, 4], [36, 39]]
  image:
    cameras: [corner2]   # of the recorded cameras, those the policy sees
    encoder: resnet18    # conv | resnet18
    features: null       # resnet18 gives 512 per camera
    batch_norm: train    # train | frozen (the loaded weights' statistics, as ACT)
    weights: null        # a resnet18 state_dict file (ImageNet weights) to start from
    shift: 4             # random shift in pixels while training (DrQ, BAKU)

autospeed:
  ratios: [0.8, 1.0, 1.2, 1.4, 1.6, 1.8, 2.0, 2.2]
  w: 0.0
  ratio_coef: 1.0
  ratio_detach: true
  error_space: unit

train:
  steps: 20000
  batch_size: 256
  lr: 3.0e-4
  log_every: 100
  checkpoint_every: 500

execution:
  window: null
  decay: 0.01

eval:
  episodes: 10           # per task
  seed: 1000
  max_steps: 500
