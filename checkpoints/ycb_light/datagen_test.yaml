# Held-out test split of heavy clutter (at least 6 objects per scene, a seed no training run used)
split: test
scenes: 20
views: 4
seed: 3000
workers: 2
scene:
  objects_per_scene: [6, 10]
