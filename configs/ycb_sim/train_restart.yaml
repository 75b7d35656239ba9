# A shorter warm restart than train_longer.yaml's, for a schedule that fits one working
# session (docs/learning.md, "Seven times the training scenes"): 10 cosine epochs from 2e-4
# (train_longer.yaml: 14 from 3e-4, 2.4 h on this machine's two cores), continued from the
# previous schedule's final epoch. Everything else as train_longer.yaml.
#   torchrun --standalone --nproc_per_node=2 -m rede.cli train --data data/ycb_sim \
#       --data data/ycb_sim:train2 ... --data data/ycb_sim:train7 --split train \
#       --out runs/ycb_sim_train7 --config configs/ycb_sim/train_restart.yaml --threads 1 \
#       --init-from runs/ycb_sim_train6/last.pt      [then --resume]
epochs: 10                # a short cosine schedule
max_steps_per_epoch: 2600   # 41.6k samples an epoch, drawn afresh each epoch (of 52k)
batch_size: 16
lr: 0.0002              # a milder warm restart than train_longer.yaml's 3e-4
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
