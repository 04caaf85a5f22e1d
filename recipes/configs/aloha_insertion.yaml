# ALOHA Insertion (state observations): ACT trained on 50 human-paced scripted
# demonstrations, vanilla (ACT's temporal ensembling) against AutoSpeed (NTA), both evaluated
# again under the high-gain controller, 50 episodes each (the paper's protocol). The small ACT
# below trains on a CPU core; the paper's size is
#   model.horizon=100 model.act.hidden_dim=256 model.act.nheads=8
#   model.act.num_encoder_layers=4 model.act.num_decoder_layers=7
seed: 0
out_dir: out/aloha_insertion
progress: true

env:
  name: aloha
  tasks: [insertion]
  high_gain: false       # the controller of the main evaluation

data:
  source: aloha
  dir: ${out_dir}/data
  num_demos: 50
  pace_model: human      # none | human: segments stretched, contact ones more
  pace_min: 0.3          # contact segments run at a pace in [pace_min, contact_pace_max]
  contact_pace_max: 0.6
  free_pace_min: 0.7     # free motion at a pace in [free_pace_min, 1]
  # the grasps 1 cm above ACT's: at ACT's the fingers close less than a millimetre above the
  # table, and a policy a millimetre lower jams them on it (docs/aloha.md, "Why Insertion fails: the grasp height")
  grasp_lift: 0.01
  max_steps: 400
  oversample: 1

model:
  head: act
  horizon: 32
  num_steps: 10          # unused by ACT
  # the state dims the policy reads: joint positions, pinch points, object poses. Not the
  # joint velocities (14:28): they read back the last command's tracking error, and a
  # policy run faster than its demonstrations sees them out of distribution
  observation_ranges: [[0, 14], [28, 48]]
  act:
    hidden_dim: 128
    nheads: 4
    num_encoder_layers: 2
    num_decoder_layers: 3
    latent_dim: 32
    dropout: 0.1
    kl_weight: 10.0

autospeed:
  # [1x, 3x]: at the paper's [1x, 4x] AutoSpeed sped through the insertion and lost it at
  # the default gains (docs/aloha.md, "Insertion on three seeds")
  ratios: [1.0, 1.5, 2.0, 2.5, 3.0]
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
  episodes: 50
  seed: 1000
  max_steps: 900         # human-paced demonstrations run up to ~760 steps
  high_gain: true        # also evaluate both methods with env.high_gain=true
