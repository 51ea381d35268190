# Any timm encoder (features_only) with a DPT fusion decoder. The decoder starts random, so
# this backbone is meant to be trained (train_backbone=true) or loaded from your own run.
_target_: vimd.models.backbones.TimmDPTBackbone
# timm model name, e.g. resnet50, convnext_tiny, efficientnet_b3, swin_tiny_patch4_window7_224.
encoder: resnet50
# Encoder levels to decode, finest first (null = the encoder's last four).
out_indices: null
features: 256
# Load ImageNet encoder weights from the local weights_path (timm format); true without an
# existing file is an error. Nothing is downloaded.
pretrained: false
weights_path: null
train_backbone: false
# Fixed network input [h, w]; null = keep aspect, short side 384, multiple of 32 (640x480 -> 512x384).
input_hw: null
resize_method: lower_bound
target_size: 384
multiple_of: 32
mean: [0.5, 0.5, 0.5]
std: [0.5, 0.5, 0.5]
non_negative: true
# Extra timm.create_model kwargs (e.g. img_size for ViT-like encoders).
encoder_kwargs: {}
