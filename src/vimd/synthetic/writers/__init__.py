"""Writers of the synthetic world in the real on-disk formats of the datasets, one per format.

* :mod:`~vimd.synthetic.writers.void` - :func:`write_void`: a VOID release tree (the default
  ``data=synthetic`` world, :class:`DemoWorldConfig`), generated in parallel workers.
* :mod:`~vimd.synthetic.writers.tartanair` - :func:`write_tartanair`: TartanAir v1 trajectories.
* :mod:`~vimd.synthetic.writers.bag` - :func:`write_bag`: an AR Table-like ROS1 bag and its
  ground-truth trajectory.
* :mod:`~vimd.synthetic.writers.common` - what they share: the IMU side file and
  ``calibration.json``, output claiming, progress, argument checks.

Formats follow ``docs/datasets.md``; depth PNGs, validity maps and RGB images are encoded by
:mod:`vimd.data.io` (the loaders' own encoders), calibrations come from
:mod:`vimd.data.calibrations`. Every writer is deterministic in ``seed``, refuses to overwrite
existing output unless ``overwrite=True`` (then it removes only the paths it would write), and
forwards ``**world_options`` to :func:`vimd.synthetic.world.world_options` (e.g. ``fps=30``,
``speed=0.5``, ``vio_drift=None``, ``prior={"scale_field_std": 0.2}``).

Extensions beyond the public formats (documented, ignored by readers that do not know them):

* VOID: ``relative_depth/<ts>.npy`` (float32 H x W monocular prior), ``absolute_pose_gt/<ts>.txt``
  (ground-truth 4x4 camera-to-world; ``absolute_pose/`` holds the drifting "VIO" poses like
  XIVO's in the real release), ``imu.txt`` per sequence (format of
  :func:`~vimd.synthetic.writers.common.write_imu_text`) and ``calibration.json``
  (:func:`~vimd.synthetic.writers.common.write_calibration`: K, T_cam_imu, IMU noise; what
  ``vimd-vio`` reads).
* TartanAir: ``relative_depth/NNNNNN_left.npy``, ``imu.txt`` and ``calibration.json`` per
  trajectory.
* AR Table: the bag plus ``<bag stem>_groundtruth.txt`` (IMU poses, 100 Hz).

The public entry points are also exported by :mod:`vimd.synthetic`.
"""
