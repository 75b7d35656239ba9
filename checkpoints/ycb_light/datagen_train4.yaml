# A fourth training split beside `train`, `train2` and `train3` for the eighth schedule
# (docs/learning.md, "Three times the training scenes").
#   rede datagen --config configs/ycb_sim/datagen_train4.yaml --objects YCB --out data/ycb_sim --resume
# trained on with: rede train --data data/ycb_sim --data data/ycb_sim:train2 --data data/ycb_sim:train3
#                             --data data/ycb_sim:train4
split: train4
scenes: 1100
views: 8
seed: 6000            # train 1000, train2 4000, train3 5000, test 3000, an earlier test 2000: disjoint
workers: 2
scene:
  objects_per_scene: [4, 10]
