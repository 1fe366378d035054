# The paper's full-scale protocol with HiVT-64 on Argoverse 1, for a GPU.
# FSN_AV1_ROOT holds the official layout: train/data, val/data (forecasting_*_v1.1) and map_files
# (pruned_argoverse_*_vector_map.xml from the Argoverse 1 API).
name: hivt_av1
seed: 0
device: cuda
adapter: hivt
model: {embed_dim: 64, num_heads: 8, dropout: 0.1, num_temporal_layers: 4, num_global_layers: 3, local_radius: 50.0}
data:
  format: argoverse1
  train: ${FSN_AV1_ROOT}/train/data
  val: ${FSN_AV1_ROOT}/val/data
  map_dir: ${FSN_AV1_ROOT}/map_files
  radius_m: 50.0
  workers: 8
  in_memory: false
horizons:
  future: 30
  table: [5, 10, 15, 20, 25, 30]
  it: 5..30            # one IT training per horizon, as the paper (26 trainings)
  labels: 5..30
  bank: 5..30
train: {epochs: 64, batch_size: 32, lr: 5.0e-4, weight_decay: 1.0e-4, grad_clip: 5.0, num_workers: 8}
labels: {source: it, score: frechet, reduction: min}
apm: {epochs: 64, lr: 5.0e-4, batch_size: 1024}
fsn: {epochs: 64, lambda_kl: 0.5, temperature: 1.0, route: all}
ablation: {scores: [frechet, fde, ade], kl: [true, false]}
eval: {batch_size: 32, miss_threshold_m: 2.0}
