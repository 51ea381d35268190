"""The pipeline's formulas, free of datasets and networks (the boxes of the paper's Fig. 2 that
have no weights): camera geometry and warping (:mod:`~vimd.ops.geometry`), global alignment of
the monocular prior to the sparse points (:mod:`~vimd.ops.alignment`), the scale scaffold
(:mod:`~vimd.ops.scaffold`), the depth metrics (:mod:`~vimd.ops.metrics`) and the uncertainty
evaluation (:mod:`~vimd.ops.uncertainty`)."""
