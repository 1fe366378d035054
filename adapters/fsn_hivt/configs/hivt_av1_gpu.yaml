# HiVT-64 at the paper's size (embed 64, 8 heads, 4 temporal and 3 global layers, 50 m radii) on the
# 2,727 shared Argoverse 1 train sequences (train and train_extra; 10 % held out as the dev split the
# convergence rule stops on), the 200 val sequences reported. Sized for one H100 in about 8 minutes
# (tools/gpu_check.py runs it and writes docs/results/gpu_av1.md): up to 40 IR epochs of batches of 16 at
# lr 1e-3 (about 150 steps each), no IT models (labels from the IR model cut to each horizon), IR+ft and
# FSN up to 6 epochs at lr 2.5e-4 under seeds 0 and 1, the KL-off row under seed 0.
name: hivt_av1_gpu
seed: 0
seeds: [0, 1]
device: cuda
adapter: hivt
model: {embed_dim: 64, num_heads: 8, dropout: 0.1, num_temporal_layers: 4, num_global_layers: 3, local_radius: 50.0}
data:
  format: argoverse1
  train:
    - ${FSN_SHARED_DATA:-../shared/data}/argoverse1/forecasting/train/data
    - ${FSN_SHARED_DATA:-../shared/data}/argoverse1/forecasting/train_extra/data
  val: ${FSN_SHARED_DATA:-../shared/data}/argoverse1/forecasting/val/data
  map_dir: ${FSN_SHARED_DATA:-../shared/data}/argoverse1/map_centerlines
  radius_m: 50.0
  workers: 8
horizons:
  future: 30
  table: [5, 10, 15, 20, 25, 30]
  it: [30]
  labels: [5, 10, 15, 20, 25, 30]
  bank: [5, 10, 15, 20, 25, 30]
train: {epochs: 40, batch_size: 16, lr: 1.0e-3, weight_decay: 1.0e-4, grad_clip: 5.0}
converge: {dev_fraction: 0.1, patience: 4, min_delta: 0.005, lr_patience: 2, lr_factor: 0.5, warmup_epochs: 1}
labels: {source: ir, score: frechet, reduction: min}
apm: {epochs: 30, lr: 1.0e-3}
fsn: {epochs: 6, lambda_kl: 0.5, route: all, lr: 2.5e-4}
ablation: {scores: [frechet], kl: [true, false], seeds: [0]}
eval: {batch_size: 64}
output: {plots: true}
