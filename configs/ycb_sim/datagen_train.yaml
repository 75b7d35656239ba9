# Training split of the shipped YCB model (rede datagen --config this.yaml --objects YCB --out DATA)
split: train
scenes: 150
views: 8
seed: 1000            # test split uses 2000: disjoint seeds
workers: 2
scene:
  physics:
    solver_iterations: 50   # as the shipped model's data was settled (the default is now 20)
  objects_per_scene: [4, 10]
render:
  msaa: 4            # as the shipped model's data was rendered (the default is now 0: faster)
