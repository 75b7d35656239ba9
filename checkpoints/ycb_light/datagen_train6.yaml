# A sixth training split beside `train` .. `train5` for a tenth schedule
# (docs/learning.md, "Five times the training scenes").
#   rede datagen --config configs/ycb_sim/datagen_train6.yaml --objects YCB --out data/ycb_sim --resume
# trained on with: rede train --data data/ycb_sim --data data/ycb_sim:train2 --data data/ycb_sim:train3
#                             --data data/ycb_sim:train4 --data data/ycb_sim:train5 --data data/ycb_sim:train6
split: train6
scenes: 1100
views: 8
seed: 8000            # train 1000, train2 4000, train3 5000, train4 6000, train5 7000, test 3000, an earlier test 2000: disjoint
workers: 2
scene:
  objects_per_scene: [4, 10]
