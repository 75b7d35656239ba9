# Training split of the shipped YCB model (rede datagen --config this.yaml --objects YCB --out DATA)
# 1100 scenes x 8 views, 4-10 objects: about 55k object samples with visib_fract >= 0.1
# (the network needs many distinct views of each object to learn its orientation).
split: train
scenes: 1100
views: 8
seed: 1000            # test split uses 3000: disjoint seeds
workers: 2
scene:
  objects_per_scene: [4, 10]
