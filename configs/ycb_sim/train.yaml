# The shipped YCB model (CPU, about 2.5 h on one core with --threads 1): the light network
# on 256-point, 96 px crops of the 57.9k-sample training split (configs/ycb_sim/datagen_train.yaml).
#   rede train --data data/ycb_sim --split train --out runs/ycb_sim --config configs/ycb_sim/train.yaml
# Top-level keys are TrainConfig fields (also command-line flags, which override them);
# the loss / network / data sections are rede.loss.LossConfig, rede.network.NetworkConfig
# and rede.data.DataConfig.  Why each setting: docs/learning.md.
epochs: 16                # the shipped run: 8, then resumed with --epochs 16 and stopped after 14
max_steps_per_epoch: 2600   # 41.6k samples an epoch, drawn afresh each epoch (of 52k)
batch_size: 16
lr: 0.001
weight_decay: 0.0
lr_schedule: cosine
lr_min: 0.00001
grad_clip: 10.0
num_workers: 0           # the crop cache makes a sample ~1.5 ms: no worker processes needed
crop_cache: true
keep_freed_memory: true   # malloc keeps freed memory for reuse: no page faults each step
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
pose_loss_start_epoch: 6 # offsets only before this epoch; the pose loss doubles a step's cost
device: auto
log_every: 50
tensorboard: false

loss:
  alpha: 0.01
  beta: 0.1
  smooth_l1_beta: 0.01   # metres: L1 beyond 1 cm (1.0 would be MSE on these scales)
  use_pose_loss: true
  symmetric_offsets: true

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
