# HPNet on the shared Argoverse 1 sample: all 2,727 train sequences (train and train_extra), all 200 val
# sequences, centerline maps; sized for the project's 2-core CPU machine (run it with OMP_NUM_THREADS=1
# NUMBA_NUM_THREADS=1 on a busy machine). Every row is read from HPNet's proposal stage, as the paper ran it
# (backbone_stage: propose, the adapter's default; docs/hpnet.md): the refinement stage is neither run nor
# trained, which also makes a training step about 0.09 s per scene here (one thread, the machine shared).
# Every training stops by the convergence rule (docs/protocol.md, "When a stage stops") on the dev split (10 %
# of the train sequences, held out); the tables read the val split only. Against the full-scale config
# (hpnet_av1.yaml):
# - hidden 32 with 4 heads, 1 attention layer, 2 lane hops, 30 m radii (agent-agent and lane-agent),
#   position/prediction attention windows of 10 steps instead of 20;
# - the 16 agents nearest to the focal agent of each scene (the metrics score the focal agent);
# - batches of 8 at lr 2e-3 for up to 30 epochs; no IT models (the labels come from the IR model cut to each
#   horizon: labels.source ir); FSN fine-tuned up to 3 epochs from the IR model at lr 5e-4.
# Seeds: IR, the labels and the pre-trained APM train once (seed 0); IR+ft (the equal-compute control: IR
# fine-tuned up to 3 epochs at lr 5e-4 in FSN's data order with HPNet's own proposal loss) and FSN repeat
# under seeds 0 and 1 (paired intervals over agents and seeds); the KL-off row trains under seed 0.
name: hpnet_av1_cpu
seed: 0
seeds: [0, 1]
device: cpu
adapter: hpnet
model: {variant: argoverse, hidden_dim: 32, num_heads: 4, num_attn_layers: 1, num_hops: 2, a2a_radius: 30.0,
        l2a_radius: 30.0, pos_duration: 10, pred_duration: 10, max_agents: 16}
data:
  format: argoverse1
  train:
    - ${FSN_SHARED_DATA:-../shared/data}/argoverse1/forecasting/train/data
    - ${FSN_SHARED_DATA:-../shared/data}/argoverse1/forecasting/train_extra/data
  val: ${FSN_SHARED_DATA:-../shared/data}/argoverse1/forecasting/val/data
  map_dir: ${FSN_SHARED_DATA:-../shared/data}/argoverse1/map_centerlines
  radius_m: 30.0
horizons:
  future: 30
  table: [5, 10, 15, 20, 25, 30]
  it: [30]
  labels: [5, 10, 15, 20, 25, 30]
  bank: [5, 10, 15, 20, 25, 30]
train: {epochs: 30, batch_size: 8, lr: 2.0e-3, weight_decay: 1.0e-4, grad_clip: 5.0}
converge: {dev_fraction: 0.1, patience: 4, min_delta: 0.005, lr_patience: 2, lr_factor: 0.5, warmup_epochs: 1}
labels: {source: ir, score: frechet, reduction: min}
apm: {epochs: 30, lr: 1.0e-3}
fsn: {epochs: 3, lambda_kl: 0.5, route: all, lr: 5.0e-4}
ablation: {scores: [frechet], kl: [true, false], seeds: [0]}
eval: {batch_size: 32}
