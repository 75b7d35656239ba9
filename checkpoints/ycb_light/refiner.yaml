# Refiner of the shipped YCB model, trained on the frozen estimator's poses:
#   rede train-refiner --data data/ycb_sim --split train --ckpt runs/ycb_sim/best.pt \
#       --out runs/ycb_sim_refiner --config configs/ycb_sim/refiner.yaml --threads 1
epochs: 4
batch_size: 16
lr: 0.001
lr_schedule: cosine
max_steps_per_epoch: 200
val_max_samples: 200
perturb_fraction: 0.5     # half the batch starts from GT perturbed by up to 10 deg / 2 cm
refiner:
  preset: light
  iterations: 2
