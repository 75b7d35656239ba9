# Held-out test split of heavy clutter (at least 6 objects per scene, other seeds)
split: test
scenes: 20
views: 4
seed: 2000
workers: 2
scene:
  physics:
    solver_iterations: 50   # as the shipped model's data was settled (the default is now 20)
  objects_per_scene: [6, 10]
render:
  msaa: 4            # as the shipped model's data was rendered (the default is now 0: faster)
