# LIBERO-10, the tasks with a scripted expert (autospeed_rl.data.libero_experts: 0, 2, 4, 6
# and 7 of the ten; docs/libero.md says why the others are left out): 50 human-paced
# demonstrations per task from placements drawn from each task's BDDL regions, state
# observations, evaluated on the 50 official initial states of each task. The demonstrations
# are scripted and state-based, not LIBERO's human ones. Each task's expert at this pace:
# python recipes/libero_expert_success.py --config recipes/configs/libero_10.yaml
seed: 0
out_dir: out/libero_10/${model.head}-${data.pace_model}-seed${seed}
progress: true

env:
  name: libero
  tasks: [LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket,
          KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it,
          LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_mug_on_the_right_plate,
          LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate_and_put_the_chocolate_pudding_to_the_right_of_the_plate,
          LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket]

data:
  source: libero
  dir: out/libero_10/data-${data.pace_model}-${data.pace_min}
  num_demos: 50
  pace_model: human
  pace_min: 0.15
  human:
    # in action units, as every pace setting: LIBERO's 1 is 5 cm (Meta-World's 1 cm), so this
    # is Meta-World's 3 mm corrective drift
    correction: 0.06
  # the human pace takes the experts' 220-310 steps to about three times as many
  max_steps: 1500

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
  error_space: unit      # the six pose dims are deltas: compare them at unit speed
  average: 0.2
  follow: 0.2

train:
  steps: 10000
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
  episodes: 50           # seeds 0-49: the official initial states, in order
  seed: 0
  max_steps: 1500
