# A seventh training split beside `train` .. `train6` for an eleventh schedule
# (docs/learning.md, "Six times the training scenes").
#   rede datagen --config configs/ycb_sim/datagen_train7.yaml --objects YCB --out data/ycb_sim --resume
# trained on with: rede train --data data/ycb_sim --data data/ycb_sim:train2 --data data/ycb_sim:train3
#                             --data data/ycb_sim:train4 --data data/ycb_sim:train5 --data data/ycb_sim:train6 --data data/ycb_sim:train7
split: train7
scenes: 1100
views: 8
seed: 9000            # train 1000, train2 4000, ..., train6 8000, test 3000, an earlier test 2000: disjoint
workers: 2
scene:
  objects_per_scene: [4, 10]
