# The demo: the whole protocol with the example backbone on generated scenes, sized for a 2-core CPU
# (under 8 minutes: docs/results/demo.md). `fsn demo` writes the scenes to runs/demo-data first
# (FSN_DEMO_DATA moves them). Every training stops by the convergence rule on the dev split (10 % of the
# train scenes, held out; docs/protocol.md, "When a stage stops"): IR and IT train up to 40 epochs at lr
# 2e-3, the fine-tunings (IR+ft, FSN) up to 6 at lr 5e-4, and the tables start with the convergence gate.
# Seeds: IR and the IT models train once (seed 0); IR+ft (the control) and FSN (Fréchet score with KL)
# repeat under seeds 0 and 1; the other Table 2 rows (KL off, the FDE score) under seed 0 only. A smaller
# ablation than the paper's (no ADE score, IT at 15 and 30 steps) keeps it short; the full one:
#   fsn demo -o "ablation.scores=[frechet,fde,ade]" -o "horizons.it=[5,10,15,20,25,30]"
name: demo
seed: 0
seeds: [0, 1]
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
  it: [15, 30]
  labels: [5, 10, 15, 20, 25, 30]
  bank: [5, 10, 15, 20, 25, 30]
train: {epochs: 40, batch_size: 32, lr: 2.0e-3}
converge: {dev_fraction: 0.1, patience: 4, min_delta: 0.005, lr_patience: 2, lr_factor: 0.5, warmup_epochs: 1}
labels: {source: it, score: frechet, reduction: min}
apm: {epochs: 15}
fsn: {epochs: 6, lambda_kl: 0.5, route: all, lr: 5.0e-4}
ablation: {scores: [frechet, fde], kl: [true, false], seeds: [0]}
