# The next YCB run (docs/learning.md, "The run with the confidence loss from the start"): the
# recipe (train.yaml) with the confidence loss from the first step, as arm H did on four
# objects, and one cosine schedule over 24 epochs. 9-12 min an epoch on one core, or 6.7 min
# in two processes on the 2 cores (11.3 min once the pose loss starts); it resumes from its
# committed run folder:
#   rede train --data data/ycb_sim --split train --out runs/ycb_sim_confstart \
#       --config configs/ycb_sim/train_confidence.yaml --threads 1 [--resume]
#   (or: torchrun --standalone --nproc_per_node=2 -m rede.cli train ... the same options)
epochs: 24                # one cosine over the whole run (the shipped run restarted it twice)
max_steps_per_epoch: 2600   # 41.6k samples an epoch, drawn afresh each epoch (of 52k)
batch_size: 16
lr: 0.001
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
pose_weight_gradient: false  # residuals without gradient (the published code's way)
pose_loss_start_epoch: 12 # the pose loss for the second half, as in arm H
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
