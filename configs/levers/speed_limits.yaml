# Issue 12 lever: the CPU profile (the shipped model's config) + the lanes' posted speed limits as an input - a last
# column of every map token and a fifth lane feature (niva.data.features; README "Levers").
# niva train --profile cpu --config configs/levers/speed_limits.yaml --out runs/speed_limits
speed_limit_features: true
