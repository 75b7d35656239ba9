# A fine-tune of the confidence-from-the-start run (train_confidence.yaml, epoch 24) with the
# pose loss's rotation term weighed 10x (alpha 0.1 instead of 0.01), everything else as the
# oversampling fine-tune's control (finetune_oversample.yaml with --oversample-factor 1: 2 epochs
# of 2600 steps, learning rate 1e-4 cosine to 1e-5, pose and confidence losses on):
# docs/learning.md, "The pose loss weighed more at the fine-tune scale".
#   rede train --data data/ycb_sim --split train --out runs/ycb_sim_rot10 \
#       --config configs/ycb_sim/finetune_rotation.yaml --threads 1 \
#       --init-from checkpoints/ycb_light/confstart_run/last.pt
# The section's other arms add --set loss.beta=0.3 (and --set loss.alpha=0.01).
epochs: 2
batch_size: 16
lr: 0.0001
weight_decay: 0.0
lr_schedule: cosine
lr_min: 1.0e-05
lr_step_epochs: 10
lr_gamma: 0.3
grad_clip: 10.0
num_workers: 0
seed: 0
val_split: null
val_fraction: 0.1
val_max_samples: 300
oversample_objects: [1, 2, 6, 11, 14]   # master chef can, cracker box, tuna fish can, pitcher base, mug
oversample_factor: 1.0
max_train_scenes: null
temperature: 0.002
n_residual_points: 128
n_residual_model_points: 256
pose_loss_start_epoch: 0
pose_weight_gradient: false
crop_cache: true
crop_cache_dir: null
datasets: null
device: auto
max_steps_per_epoch: 2600
log_every: 50
tensorboard: false
amp: false
amp_dtype: bf16
dist_backend: auto
sync_batchnorm: true
loss:
  alpha: 0.1   # 10x the recipe: the pose loss weighs the rotation more
  beta: 0.1
  smooth_l1_beta: 0.01
  use_pose_loss: true
  symmetric_offsets: true
  confidence_weight: 1.0
network:
  preset: light
  emb_dim: null
  cnn_widths: null
  point_dims: null
  fusion_dim: null
  global_dim: null
  head_dims: null
  point_scale: 0.1
data:
  num_points: 256
  crop_size: 96
  crop_scale: 1.1
  crop_margin: 4
  min_visib_fract: 0.1
  min_valid_points: 30
  mask_source: gt
  mask_noise:
    erode_prob: 0.35
    dilate_prob: 0.35
    morph_fract: 0.08
    morph_max_px: 8
    shift_prob: 0.5
    shift_fract: 0.08
    blob_prob: 0.5
    max_blobs: 3
    blob_radius:
    - 0.05
    - 0.2
    min_keep_fract: 0.6
    max_tries: 5
    drop_prob: 0.0
  augment: true
  augmentation:
    brightness: 0.2
    contrast: 0.2
    saturation: 0.2
    hue: 0.03
    rgb_noise_std: 3.0
    depth_noise_std: 0.001
    occluder_prob: 0.3
    max_occluders: 2
    occluder_size:
    - 0.15
    - 0.45
    occluder_max_cover: 0.5
    occluder_depth_offset:
    - 0.01
    - 0.1
    occluder_invalid_prob: 0.25
  n_model_points: 500
  n_fps_keypoints: 8
  verify_points: 0
  obj_ids: null
init_from: null          # given on the command line: --init-from RUN/last.pt
