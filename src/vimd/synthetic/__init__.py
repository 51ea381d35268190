"""vimd's synthetic visual-inertial world: scenes, ray casting, trajectories, IMU, VIO, priors.

The default data of ``python train.py`` and the source of every loader test's fixtures:

* :mod:`~vimd.synthetic.scene` - analytic rooms of boxes, spheres and cylinders, lights;
  :func:`random_scene`.
* :mod:`~vimd.synthetic.primitives` - the room and the shapes: ray hits, normals, distances.
* :mod:`~vimd.synthetic.texture` - procedural solid textures.
* :mod:`~vimd.synthetic.render` - vectorised ray casting of RGB and metric z-depth.
* :mod:`~vimd.synthetic.trajectory` - smooth hand-held 6-DoF camera paths.
* :mod:`~vimd.synthetic.imu` - :func:`simulate_imu` (splines + the paper's noise model),
  :func:`integrate_imu`.
* :mod:`~vimd.synthetic.vio` - :func:`track_sparse_points` (OpenCV corners + KLT),
  :class:`VioErrorModel`, :func:`vio_poses`.
* :mod:`~vimd.synthetic.prior` - :func:`monocular_prior`, the affine-invariant depth prior.
* :mod:`~vimd.synthetic.world` - :class:`WorldOptions`, :func:`generate_sequence`.
* :mod:`~vimd.synthetic.randomize` - :class:`DomainRandomization` (per-sequence ranges of
  everything above: the ``data=synthetic_large`` world).
* :mod:`~vimd.synthetic.plan` - :func:`plan_sequence`: one sequence's settings drawn from them.
* :mod:`~vimd.synthetic.raycast` - the compiled (numba) ray caster behind :func:`render`.
* :mod:`~vimd.synthetic.parallel` - :func:`run_parallel`, worker processes for the writers.
* :mod:`~vimd.synthetic.writers` - one module per format: :func:`write_void`,
  :func:`write_tartanair`, :func:`write_bag`, :func:`demo_dataset_options`.
"""

from vimd.synthetic.imu import ImuData, ImuNoise, integrate_imu, simulate_imu
from vimd.synthetic.plan import plan_sequence
from vimd.synthetic.prior import PriorOptions, global_fit_error, monocular_prior
from vimd.synthetic.randomize import DomainRandomization
from vimd.synthetic.render import render
from vimd.synthetic.scene import Scene, SceneOptions, random_scene
from vimd.synthetic.trajectory import TrajectoryOptions, random_trajectory
from vimd.synthetic.vio import VioDriftModel, VioErrorModel, track_sparse_points, vio_poses
from vimd.synthetic.world import SequenceData, WorldOptions, generate_sequence, world_options
from vimd.synthetic.writers.bag import write_bag
from vimd.synthetic.writers.tartanair import write_tartanair
from vimd.synthetic.writers.void import DemoWorldConfig, demo_dataset_options, write_void

__all__ = [
    "DemoWorldConfig",
    "DomainRandomization",
    "ImuData",
    "ImuNoise",
    "PriorOptions",
    "Scene",
    "SceneOptions",
    "SequenceData",
    "TrajectoryOptions",
    "VioDriftModel",
    "VioErrorModel",
    "WorldOptions",
    "demo_dataset_options",
    "generate_sequence",
    "global_fit_error",
    "integrate_imu",
    "monocular_prior",
    "plan_sequence",
    "random_scene",
    "random_trajectory",
    "render",
    "simulate_imu",
    "track_sparse_points",
    "vio_poses",
    "world_options",
    "write_bag",
    "write_tartanair",
    "write_void",
]
