# MiDaS DPT-Hybrid (ViT-B/16 + ResNet-50 on timm, DPT decoder), 123 M parameters, frozen by default.
_target_: vimd.models.backbones.DPTHybridBackbone
# The official checkpoint, loaded strictly; never downloaded. null = random init (tests only).
weights_path: ${paths.weights_dir}/dpt_hybrid-midas-501f0c75.pt
# Fine-tune the backbone with the model (false: frozen, eval mode, no gradients).
train_backbone: false
# Fixed network input [h, w]; null = MiDaS "minimal" rule (640x480 -> 512x384, as VI-Depth).
# The paper's setting is [224, 384].
input_hw: null
# MiDaS resize rule: minimal | upper_bound | lower_bound, target side, multiple of.
resize_method: minimal
target_size: 384
multiple_of: 32
# Transformer blocks tapped for the two coarse levels (MiDaS: 8 and 11).
vit_hooks: [8, 11]
features: 256
# Permit a full (unsafe) unpickle of a trusted checkpoint that weights_only=True refuses.
allow_pickle: false
