"""vimd: visual-inertial metric dense depth.

Pipeline, one module per box: data (`vimd.data`) -> depth backbone (`vimd.models.backbones`)
-> global alignment (`vimd.ops.alignment`) and scale scaffold (`vimd.ops.scaffold`) -> refiner
(`vimd.models.refiner`) -> loss (`vimd.models.losses`) and metrics (`vimd.ops.metrics`).
"""

from typing import Any

__version__ = "0.1.0"


def predict(*args: Any, **kwargs: Any) -> Any:
    """Dense metric depth for a sequence: see :func:`vimd.workflow.inference.predict`
    (imported lazily so ``import vimd`` stays light)."""
    from vimd.workflow.inference import predict as _predict

    return _predict(*args, **kwargs)


__all__ = ["__version__", "predict"]
