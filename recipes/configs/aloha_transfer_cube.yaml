# ALOHA Transfer Cube (state observations): ACT trained on 50 human-paced scripted
# demonstrations, vanilla (ACT's temporal ensembling) against AutoSpeed (NTA), both evaluated
# again under the high-gain controller. The small ACT below trains on a CPU core; the
# paper's size is
#   model.horizon=100 model.act.hidden_dim=256 model.act.nheads=8
#   model.act.num_encoder_layers=4 model.act.num_decoder_layers=7
seed: 0
out_dir: out/aloha_transfer_cube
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
  # [1x, 3x]: with the paper's [1x, 4x] ablation range the 6000-step policies of two of three
  # training seeds stalled after the lift at the set's top (docs/aloha.md, its earlier measurements)
  ratios: [1.0, 1.5, 2.0, 2.5, 3.0]
  # the cost's style constant: below 0 leans to faster candidates (the paper's w). -2 ran
  # faster than 0 on every training seed measured, at about the same success under these
  # gains and less under high gain (docs/aloha.md, its earlier measurements; seed 0 again on
  # the current code: docs/frontier.md, "One w for both ALOHA tasks")
  w: -2.0
  ratio_coef: 0.01       # the ratio loss reaches the decoder: at 1.0 it swamps ACT's L1 (see the note)
  error_space: action    # every ALOHA dim is an absolute joint target
  average: 0.0           # ACT is not generative: "select" throughout
  follow: 0.0

train:
  # 3000 steps left AutoSpeed short of vanilla's success at the default gains, and vanilla
  # faster than its demonstrations; at 6000 both methods' ACT fits them closer
  # (docs/aloha.md, its earlier measurements)
  steps: 6000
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
  max_steps: 600         # human-paced demonstrations run up to ~420 steps
  high_gain: true        # also evaluate both methods with env.high_gain=true
