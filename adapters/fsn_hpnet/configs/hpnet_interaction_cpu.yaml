# HPNet (INTERACTION variant: no probability head, one mode per scene in its loss) on generated INTERACTION
# scenes (fsn generate DIR --format interaction; the same 1,600 train and 120 val cases as
# hivt_interaction_cpu.yaml), the INTERACTION half of Table 1 in joint metrics (eval.metrics auto = joint:
# minJointADE, minJointFDE, cross collision rate), every row from HPNet's proposal stage (the paper's
# setting; docs/hpnet.md). Sized down as hpnet_av1_cpu.yaml says (hidden 32, 4 heads, 1 attention layer,
# 2 lane hops, 30 m radii, the 16 agents nearest to the scene's anchor); labels chosen per scene
# (labels.reduction: scene); every training stops by the convergence rule on the dev split.
#   fsn generate runs/interaction-data --format interaction --train 1600 --val 120 --seed 0
#   FSN_INTERACTION_DATA=runs/interaction-data OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 \
#       fsn run adapters/fsn_hpnet/configs/hpnet_interaction_cpu.yaml
name: hpnet_interaction_cpu
seed: 0
seeds: [0, 1, 2]
device: cpu
adapter: hpnet
model: {variant: interaction, num_historical_steps: 10, hidden_dim: 32, num_heads: 4, num_attn_layers: 1,
        num_hops: 2, a2a_radius: 30.0, l2a_radius: 30.0, max_agents: 16}
data:
  format: interaction
  train: ${FSN_INTERACTION_DATA:-runs/interaction-data}/train
  val: ${FSN_INTERACTION_DATA:-runs/interaction-data}/val
  map_dir: ${FSN_INTERACTION_DATA:-runs/interaction-data}/maps
  radius_m: 30.0
horizons:
  future: 30
  table: [5, 10, 15, 20, 25, 30]
  it: [30]
  labels: [5, 10, 15, 20, 25, 30]
  bank: [5, 10, 15, 20, 25, 30]
train: {epochs: 30, batch_size: 8, lr: 2.0e-3, weight_decay: 1.0e-4, grad_clip: 5.0}
converge: {dev_fraction: 0.1, patience: 4, min_delta: 0.005, lr_patience: 2, lr_factor: 0.5, warmup_epochs: 1}
labels: {source: ir, score: frechet, reduction: scene}
apm: {epochs: 30, lr: 1.0e-3}
fsn: {epochs: 2, lambda_kl: 0.5, route: all, lr: 5.0e-4}
ablation: {scores: [frechet], kl: [true, false], seeds: [0]}
eval: {batch_size: 32, cv_window: 10}
