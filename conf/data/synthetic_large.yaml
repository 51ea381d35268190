# @package _global_
# The large domain-randomised synthetic world (training + in-distribution test), VOID layout.
# Every sequence draws its own scene family (room / corridor / cluttered desk / hall), textures,
# lighting and exposure, field of view (50-90 deg), motion (1-8 cm per frame, rotation-dominant
# segments, shake), monocular-prior error families, VIO noise/outliers/drift and number of
# tracked points (50-1500 per frame): vimd.synthetic.randomize.DomainRandomization, whose
# defaults are this world's ranges. The test split is 8 held-out sequences of the same
# generator. Generated once (in parallel, all cores) into paths.cache_dir; the loader options
# are those of data=synthetic except the ones set below.
defaults:
  - synthetic
  - _self_

data:
  # The single density folder is nominal: each sequence tracks its own number of points
  # (randomize.density, log-uniform 50-1500), the same for train and test.
  density: 500
  generation:
    seed: 1000
    # 200 training sequences (4,800 frames, ~4 min to generate on 2 cores): with 48 the refiner
    # drifted from its start on held-out sequences within the first epoch (val iMAE 38.6 ->
    # 42-47 after 45-90 steps); the test split is the same 8 sequences for any count.
    n_train_sequences: 200
    n_test_sequences: 8
    n_frames: 24
    height: 240
    width: 320
    densities: [500]
    # Worker processes (null = all cores); not part of the cache key (same tree for any count).
    workers: null
    # Generator revision (part of the cache key only): bumped when vimd.synthetic changes
    # what these options produce, so cached trees are regenerated.
    revision: 1
    progress: true
    # Ranges per sequence; {} = the defaults of DomainRandomization (listed in its docstring).
    # Any field may be overridden, e.g. data.generation.randomize.hfov_deg=[60,70].
    randomize: {}
  # References at least 0.10 m away, as VOID's keyframes: VIO's relative-pose error between
  # frames is ~0.5 cm / 0.15 deg here (realistic), which at 3 cm baselines is 11 % of the
  # parallax the multi-view cost measures, at 0.10 m 5 % (docs/notes/accuracy_benchmark_2026-12-17.md).
  min_translation: 0.10
  # Every frame is a training target with references >= 0.10 m along its own keyframe chain
  # (3,681 training samples from the 200 sequences; keyframes only: ~760), as evaluation does.
  train_targets: all
  # Halls are up to ~12 m deep and VIO points reach 5-10 m (VOID itself is evaluated at 5 m).
  sparse_max_depth: 10.0
  gt_max_depth: 10.0
