"""Depth backbones, the VIMD refiner, the SML and GA baselines, and losses."""
