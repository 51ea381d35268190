"""Depth backbones: image batch -> relative inverse depth ``(B, 1, H, W)`` at the input size.

``dpt_hybrid`` (MiDaS DPT-Hybrid, official checkpoint), ``timm_dpt`` (any timm encoder with a
DPT decoder) and ``precomputed`` (the cache written by ``vimd-prepare cache-depth``); each is a
:class:`DepthBackbone` chosen with ``model/backbone=<name>``.
"""

from vimd.models.backbones.base import DepthBackbone
from vimd.models.backbones.dpt_hybrid import DPTHybridBackbone
from vimd.models.backbones.precomputed import PrecomputedBackbone
from vimd.models.backbones.timm_dpt import TimmDPTBackbone

__all__ = ["DPTHybridBackbone", "DepthBackbone", "PrecomputedBackbone", "TimmDPTBackbone"]
