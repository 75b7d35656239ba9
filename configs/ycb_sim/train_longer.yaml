# The shipped run trained longer (docs/learning.md, "A second schedule from epoch 24"): the
# confidence-from-the-start recipe (train_confidence.yaml) continued from its epoch 24 with a
# second cosine schedule of 14 epochs from 3e-4, the pose loss on from the first step; the
# measurements point to training length as the lever (the texture arms: 4x the steps took the
# cans from 99 to 44 deg). About 6 min an epoch on one core of this machine, alone:
#   rede train --data data/ycb_sim --split train --out runs/ycb_sim_longer \
#       --config configs/ycb_sim/train_longer.yaml --threads 1 \
#       --init-from checkpoints/ycb_light/confstart_run/last.pt      [then --resume]
epochs: 14                # a second cosine schedule (the first: train_confidence.yaml's 24)
max_steps_per_epoch: 2600   # 41.6k samples an epoch, drawn afresh each epoch (of 52k)
batch_size: 16
lr: 0.0003              # a warm restart below the first schedule's 1e-3
weight_decay: 0.0
lr_schedule: cosine
lr_min: 0.00001
grad_clip: 10.0
num_workers: 0           # the crop cache makes a sample ~1.5 ms: no worker processes needed
crop_cache: true
seed: 0
val_split: null          # or a split of the same data set; null: hold out val_fraction of the scenes
val_fraction: 0.1
val_max_samples: 300
temperature: 0.002       # DOE softmax temperature, metres
n_residual_points: 128   # DOE candidate scoring on point subsets (speed)
n_residual_model_points: 256
# distance_field: 64    # pose-loss residuals from distance fields: 1.36x faster, the same
#                       # model (docs/learning.md); off here to train as the shipped model did
pose_weight_gradient: false  # residuals without gradient (the published code's way)
pose_loss_start_epoch: 0  # on from the start: the weights were trained with it
device: auto
log_every: 50
tensorboard: false

loss:
  alpha: 0.01
  beta: 0.1
  smooth_l1_beta: 0.01   # metres: L1 beyond 1 cm (1.0 would be MSE on these scales)
  use_pose_loss: true
  symmetric_offsets: true
  confidence_weight: 1.0 # the confidence loss from the first step (arm H)

network:
  preset: light          # n_objects / num_keypoints come from the data set
  point_scale: 0.1       # the point branch in decimetres

data:
  num_points: 256
  crop_size: 96
  min_visib_fract: 0.1
  min_valid_points: 30
  mask_source: gt
  augment: true
  n_model_points: 500
  n_fps_keypoints: 8
