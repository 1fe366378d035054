# The demo: the whole protocol with the example backbone on generated scenes, sized for a 2-core CPU.
# `fsn demo` writes the scenes to runs/demo-data first (FSN_DEMO_DATA moves them).
# Seeds: IR and the IT models train once (seed 0); IR+ft (the control) and FSN (Fréchet score with KL)
# repeat under seeds 0, 1, 2; the other Table 2 rows (KL off, FDE and ADE scores) under seed 0 only.
name: demo
seed: 0
seeds: [0, 1, 2]
device: cpu
adapter: example
model: {dim: 64, heads: 4}
data:
  format: argoverse1
  train: ${FSN_DEMO_DATA:-runs/demo-data}/train/data
  val: ${FSN_DEMO_DATA:-runs/demo-data}/val/data
  map_dir: ${FSN_DEMO_DATA:-runs/demo-data}/map_files
horizons:
  future: 30
  table: [5, 10, 15, 20, 25, 30]
  it: [5, 10, 15, 20, 25, 30]
  labels: [5, 10, 15, 20, 25, 30]
  bank: [5, 10, 15, 20, 25, 30]
train: {epochs: 12, batch_size: 32, lr: 2.0e-3}
labels: {source: it, score: frechet, reduction: min}
apm: {epochs: 15}
fsn: {epochs: 8, lambda_kl: 0.5, route: all}
ablation: {scores: [frechet, fde, ade], kl: [true, false], seeds: [0]}
