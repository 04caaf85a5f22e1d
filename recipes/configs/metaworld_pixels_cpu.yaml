# make demo's comparison on pixels, sized for 2 CPU cores: the four quick tasks, the policy
# sees the corner2 camera at 84 x 84 (through the small convnet) and the hand, gripper and
# goal of the state, not the objects: where the button, drawer or window is comes from the
# image. Rendered at the fast quality (no shadows, reflections, multisampling: several
# times the frame rate of a software OpenGL). The results are in docs/cameras.md.
# metaworld_pixels.yaml is the ResNet-18 variant for a GPU.
seed: 0
out_dir: out/metaworld_pixels_cpu
progress: true

env:
  name: metaworld
  tasks: [reach-v3, drawer-close-v3, button-press-topdown-v3, window-open-v3]

data:
  source: metaworld
  dir: ${out_dir}/data
  num_demos: 20          # per task
  pace_model: human
  pace_min: 0.15
  max_steps: 500
  cameras: [corner2]
  image_size: [84, 84]   # BAKU's Meta-World size
  render_quality: fast   # full | fast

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
    encoder: conv        # conv | resnet18
    features: 64         # per camera
    weights: null
    shift: 4             # random shift in pixels while training (DrQ, BAKU)

autospeed:
  ratios: [0.8, 1.0, 1.2, 1.4, 1.6, 1.8, 2.0, 2.2]
  w: 0.0
  ratio_coef: 1.0
  ratio_detach: true
  error_space: unit

train:
  steps: 3000
  batch_size: 64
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
