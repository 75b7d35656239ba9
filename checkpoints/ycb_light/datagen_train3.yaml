# A third training split beside `train` and `train2` for the next schedule (docs/learning.md,
# "Twice the training scenes": doubling the scenes gave +1.53 on validation where another
# schedule on the same scenes gave +0.32).
#   rede datagen --config configs/ycb_sim/datagen_train3.yaml --objects YCB --out data/ycb_sim --resume
# trained on with: rede train --data data/ycb_sim --data data/ycb_sim:train2 --data data/ycb_sim:train3
split: train3
scenes: 1100
views: 8
seed: 5000            # train 1000, train2 4000, test 3000, an earlier test split 2000: disjoint seeds
workers: 2
scene:
  objects_per_scene: [4, 10]
