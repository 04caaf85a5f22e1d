# aloha_transfer_cube_pixels.yaml sized for 2 CPU cores: the top camera at 96 x 128, rendered
# at the fast quality, through the small convnet, with the joint positions. No run of it has
# kept a results file yet (docs/cameras.md).
seed: 0
out_dir: out/aloha_transfer_cube_pixels_cpu
progress: true

env:
  name: aloha
  tasks: [transfer_cube]
  high_gain: false       # the controller of the main evaluation

data:
  source: aloha
  dir: ${out_dir}/data
  num_demos: 50
  pace_model: human      # none | human: segments stretched, contact ones more
  pace_min: 0.3          # contact segments run at a pace in [pace_min, contact_pace_max]
  contact_pace_max: 0.6
  free_pace_min: 0.7     # free motion at a pace in [free_pace_min, 1]
  max_steps: 400
  oversample: 1
  cameras: [top]
  image_size: [96, 128]
  render_quality: fast   # full | fast

model:
  head: act
  horizon: 32
  num_steps: 10          # unused by ACT
  # the joint positions only, as ACT: the cube's pose is the camera's to find (and the
  # joint velocities 14:28 read back the tracking error, out of distribution when faster)
  observation_ranges: [[0, 14]]
  image:
    cameras: [top]       # of the recorded cameras, those the policy sees
    encoder: conv        # conv | resnet18
    features: 64         # per camera
    weights: null
    shift: 4             # random shift in pixels while training (DrQ, BAKU)
  act:
    hidden_dim: 128
    nheads: 4
    num_encoder_layers: 2
    num_decoder_layers: 3
    latent_dim: 32
    dropout: 0.1
    kl_weight: 10.0

autospeed:
  ratios: [1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0]   # the paper's [1x, 4x] ablation range
  w: 0.0
  ratio_coef: 0.01       # the ratio loss reaches the decoder: at 1.0 it swamps ACT's L1 (see the note)
  error_space: action    # every ALOHA dim is an absolute joint target
  average: 0.0           # ACT is not generative: "select" throughout
  follow: 0.0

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
  episodes: 20
  seed: 1000
  max_steps: 600         # human-paced demonstrations run up to ~420 steps
  high_gain: false       # true: also evaluate both methods with env.high_gain=true
