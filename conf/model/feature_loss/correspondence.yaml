# Correspondence loss on the refiner's feature encoder (vimd.models.correspondence): InfoNCE on
# the known reference location of every sampled target pixel, from ground-truth depth and the
# ground-truth relative poses (T_ref_tgt_gt; the synthetic world and TartanAir have them).
# `python train.py model/feature_loss=correspondence`; training only, inference is unchanged.
_target_: vimd.models.correspondence.CorrespondenceLoss
weight: 0.1
points: 256
local_negatives: 16
radius: [1.5, 8.0]   # feature pixels
temperature: 0.1
min_depth: ${..sparse_min_depth}
max_depth: ${..eval_max_depth}
