# A second training split beside `train` (docs/learning.md, "Twice the training scenes"):
# the shipped model scores ADD(-S) AUC 82 / rotation median 13.5 deg on its training scenes
# against 77 / 20 deg on the held-out ones, so more distinct scenes are the next lever.
#   rede datagen --config configs/ycb_sim/datagen_train2.yaml --objects YCB --out data/ycb_sim
# trained on together with `train`: rede train --data data/ycb_sim --data data/ycb_sim:train2
# (validation is held out of the first data set's scenes only, the same as without train2).
split: train2
scenes: 1100
views: 8
seed: 4000            # train 1000, test 3000, an earlier test split 2000: disjoint seeds
workers: 2
scene:
  objects_per_scene: [4, 10]
