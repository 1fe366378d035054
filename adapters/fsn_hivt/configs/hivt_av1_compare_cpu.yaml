# One harness for orig, rm, FLN, FLN's isolated training, LaKD, FSN and FSN on LaKD's encoder (fsn+lakd):
# HiVT-64 on the shared Argoverse 1 sample's 1,000 `train` sequences (not train_extra: every strategy and
# control fine-tunes over the train scenes, so the run's cost grows with them; 2,727 sequences would take
# about three times as long as this one), all 200 val sequences, centerline maps; run it with
# OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1. Every training stops by the convergence rule (docs/protocol.md,
# "When a stage stops") on the dev split (10 % of the train sequences, held out): orig on its full-history
# dev minFDE at 30 steps, every fine-tuned strategy and control on the mean over compare.lengths of the dev
# minFDE at 30 steps with histories cut to each length. Against the papers' setting (full Argoverse 1,
# HiVT-128 trained 64 epochs per method, observation lengths 2..20):
# - a 30 m local radius (as hivt_av1_cpu.yaml); orig trains up to 50 epochs of batches of 8 at lr 2e-3
#   (HiVT needs optimiser steps: docs/results/hivt_av1_cpu.md);
# - every strategy starts from the one shared orig model and fine-tunes it up to 2 epochs (compare.epochs)
#   at lr 5e-4 in the data order of its seed; FLN and LaKD train from scratch in their papers;
# - each strategy is read against its equal-compute control, orig fine-tuned with HiVT's own loss on full
#   histories for as many sample-passes: orig+ft (rm, fsn: 1 pass per sample and epoch), orig+ft3x (fln over
#   3 lengths, lakd over 3 truncations, isolated over its 3 lengths), orig+ft4x (fsn+lakd);
# - observation lengths 2, 5, 10, 15, 20 evaluated (not all 19: the matrix costs one val pass per strategy,
#   seed and length), K = 6 and K = 1 columns; seeds 0 and 1 for every fine-tuned strategy (orig trains once).
name: hivt_av1_compare_cpu
seed: 0
seeds: [0, 1]
device: cpu
adapter: hivt
model: {embed_dim: 64, local_radius: 30.0}
data:
  format: argoverse1
  train: ${FSN_SHARED_DATA:-../shared/data}/argoverse1/forecasting/train/data
  val: ${FSN_SHARED_DATA:-../shared/data}/argoverse1/forecasting/val/data
  map_dir: ${FSN_SHARED_DATA:-../shared/data}/argoverse1/map_centerlines
  radius_m: 30.0
horizons:
  future: 30
  table: [5, 10, 15, 20, 25, 30]
  it: [30]
  labels: [5, 10, 15, 20, 25, 30]
  bank: [5, 10, 15, 20, 25, 30]
train: {epochs: 50, batch_size: 8, lr: 2.0e-3, weight_decay: 1.0e-4}
converge: {dev_fraction: 0.1, patience: 4, min_delta: 0.005, lr_patience: 2, lr_factor: 0.5, warmup_epochs: 1}
labels: {source: ir, score: frechet, reduction: min}
apm: {epochs: 30, lr: 1.0e-3}
fsn: {lambda_kl: 0.5, route: all, lr: 5.0e-4}
strategies: [orig, rm, fln, isolated, lakd, fsn, fsn+lakd]
compare: {epochs: 2, lengths: [2, 5, 10, 15, 20], reference: orig}
rm: {min_length: 2}
fln: {lengths: [3, 8, 20], calibration_weight: 1.0, divergence: mse}
isolated: {lengths: [3, 8, 20]}
lakd: {truncations: 3, min_length: 2, gamma: -1.0, lambda_kl: 1.0, soft_mask: true}
eval: {batch_size: 32}
