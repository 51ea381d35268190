"""vimd: visual-inertial metric dense depth.

Pipeline, one module per box: data (`vimd.data`) -> depth backbone (`vimd.models.backbones`)
-> global alignment (`vimd.alignment`) and scale scaffold (`vimd.scaffold`) -> refiner
(`vimd.models.refiner`) -> loss (`vimd.models.losses`) and metrics (`vimd.metrics`).
"""

__version__ = "0.1.0"
