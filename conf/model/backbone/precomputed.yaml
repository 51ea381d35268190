# Relative depth cached on disk (`vimd-prepare cache-depth backbone=dpt_hybrid data=<name>`, or a
# dataset that ships relative_depth/): the sample's `rel_depth` is used, no network runs.
_target_: vimd.models.backbones.PrecomputedBackbone
