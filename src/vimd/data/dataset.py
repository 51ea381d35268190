"""The multi-view dataset every vimd DataModule uses.

:class:`MultiViewDataset` takes indexed sequences (``{sequence: [Frame, ...]}``), pairs targets
with references (:mod:`vimd.data.references`), and loads each sample through the stages of
:mod:`vimd.data.views` (read -> crop/resize -> sparse reduction -> augment / test-time pose
noise -> to-sample), returning samples in the :mod:`vimd.data.sample` schema.

Bad frames found while loading (corrupt PNG, size mismatch, no valid sparse point, ...) raise
:class:`vimd.data.io.DatasetError` naming the file with ``on_invalid="error"`` (default). With
``on_invalid="skip"`` a training sample is replaced by the next good one, counted in
``skipped["load"]`` (per worker process) and logged as a warning; validation and test sets are
checked once when built (:meth:`MultiViewDataset.drop_invalid`) and bad samples are *dropped*,
never duplicated, so ``n_images`` counts each evaluated frame once.
"""

from __future__ import annotations

import logging
from collections import Counter

import numpy as np
import torch
from torch.utils.data import Dataset

from vimd.data import transforms as tf
from vimd.data import views
from vimd.data.frame import Frame
from vimd.data.io import DatasetError
from vimd.data.references import Targets, select_references, within_motion_limits
from vimd.data.sample import Sample, SampleMeta
from vimd.data.views import ViewOptions

log = logging.getLogger(__name__)


class MultiViewDataset(Dataset):
    """Targets with references from indexed sequences, returning :class:`vimd.data.sample.Sample`.

    Args:
        sequences: ``{sequence: [Frame, ...]}`` in time order.
        dataset: name written to ``meta["dataset"]``.
        references: reference offsets in the filtered index.
        min_translation: keyframe filter threshold (m).
        targets: ``"keyframes"`` or ``"all"`` (see :mod:`vimd.data.references`).
        reference_fallback: see :func:`vimd.data.references.select_references`.
        max_translation: skip targets with a reference farther than this (m); ``None``: off.
        max_rotation_deg: ... or rotated more than this (deg); ``None``: off.
        options: :class:`vimd.data.views.ViewOptions`.
        augment: training augmentations, or ``None`` (evaluation).
        reduction: percent of valid sparse points dropped (seeded per sample).
        reduction_seed: base seed of the reduction.
        pose_noise: ``(translation_m, rotation_deg)`` test-time reference-pose noise.
        noise_seed: base seed of the pose noise (seeded per sample, reproducible).
    """

    def __init__(
        self,
        sequences: dict[str, list[Frame]],
        *,
        dataset: str,
        references: list[int] | tuple[int, ...] = (-1, 1),
        min_translation: float = 0.10,
        targets: Targets = "keyframes",
        reference_fallback: bool = True,
        max_translation: float | None = None,
        max_rotation_deg: float | None = None,
        options: ViewOptions | None = None,
        augment: tf.AugmentConfig | None = None,
        reduction: float = 0.0,
        reduction_seed: int = 0,
        pose_noise: tuple[float, float] = (0.0, 0.0),
        noise_seed: int = 0,
    ) -> None:
        self.dataset = dataset
        self.options = options or ViewOptions()
        self.augment = augment
        self.reduction = float(reduction)
        self.reduction_seed = int(reduction_seed)
        self.pose_noise = (float(pose_noise[0]), float(pose_noise[1]))
        self.noise_seed = int(noise_seed)
        self.skipped: Counter[str] = Counter()
        self.items: list[tuple[Frame, list[Frame]]] = []
        offsets = [int(o) for o in references]
        for name, frames in sequences.items():
            if not frames:
                continue
            positions = np.stack([f.pose[:3, 3] for f in frames])
            pairs, n_skip = select_references(
                positions, offsets, min_translation, targets, reference_fallback
            )
            if n_skip:
                self.skipped["too_short"] += n_skip
                log.info(
                    "%s/%s: %d of %d frames skipped as targets (not enough frames moving > "
                    "%.3f m for references %s)",
                    dataset,
                    name,
                    n_skip,
                    len(frames),
                    min_translation,
                    offsets,
                )
            for i, refs in pairs:
                tgt, ref_frames = frames[i], [frames[j] for j in refs]
                if not within_motion_limits(
                    tgt.pose, [r.pose for r in ref_frames], max_translation, max_rotation_deg
                ):
                    self.skipped["too_far"] += 1
                    continue
                self.items.append((tgt, ref_frames))
        if self.skipped:
            log.warning(
                "%s: skipped targets %s; %d samples remain",
                dataset,
                dict(self.skipped),
                len(self.items),
            )
        # Every indexed sample; `items` may drop failing ones (drop_invalid, evaluation).
        self.all_items = list(self.items)
        self.evaluation = False
        if not self.items:
            raise DatasetError(
                f"{dataset}: no usable samples in {len(sequences)} sequence(s) "
                f"{sorted(sequences)[:5]}: every sequence is too short for references {offsets} "
                f"with min_translation {min_translation} m (skipped: {dict(self.skipped)})"
            )

    def __len__(self) -> int:
        return len(self.items)

    def drop_invalid(self) -> int:
        """Load every sample once and remove those that fail (evaluation with
        ``on_invalid="skip"``): a metric over a duplicated neighbour would count one frame
        twice. Returns how many were dropped (also in ``skipped["load"]``, logged)."""
        self.evaluation = True  # from now on a failing sample raises instead of being replaced
        self.items = self.all_items
        keep: list[tuple[Frame, list[Frame]]] = []
        for i, item in enumerate(self.items):
            try:
                self._load(i)
            except DatasetError as err:
                self.skipped["load"] += 1
                log.warning("%s: dropping sample %s (%s)", self.dataset, item[0].image_path, err)
                continue
            keep.append(item)
        dropped = len(self.items) - len(keep)
        if not keep:
            raise DatasetError(f"{self.dataset}: every one of {dropped} samples failed to load")
        if dropped:
            log.warning(
                "%s: dropped %d of %d samples that failed to load; %d remain",
                self.dataset,
                dropped,
                len(self.items),
                len(keep),
            )
        self.items = keep
        return dropped

    def __getitem__(self, index: int) -> Sample:
        """Return sample ``index`` (see :mod:`vimd.data.sample` for keys and shapes)."""
        if self.options.on_invalid == "error" or self.evaluation:
            return self._load(index)
        for attempt in range(min(len(self), 16)):
            i = (index + attempt) % len(self)
            try:
                return self._load(i)
            except DatasetError as err:
                self.skipped["load"] += 1
                log.warning(
                    "skipping sample %d (%s); skipped so far: %d", i, err, self.skipped["load"]
                )
        raise DatasetError(f"{self.dataset}: 16 consecutive samples from {index} failed to load")

    def _load(self, index: int) -> Sample:
        """read -> crop/resize -> sparse reduction -> augment / pose noise -> to-sample."""
        tgt, refs = self.items[index]
        v = views.read_views(tgt, refs, self.options)
        v = views.crop_and_resize(v, self.options, where=tgt.image_path)
        if self.reduction > 0:
            # Seeded by sequence and timestamp, not the path: the same points are dropped
            # wherever the dataset is stored.
            seed = tf.stable_seed(self.reduction_seed, self.reduction, tgt.sequence, tgt.timestamp)
            v = views.reduce_sparse(v, self.reduction, seed, where=tgt.sparse_path)
        if self.augment is not None:
            # From torch's generator, which the DataLoader seeds differently in each worker.
            rng = np.random.default_rng(int(torch.randint(0, 2**31 - 1, ()).item()))
            v = views.augment(v, self.augment, rng)
        if self.pose_noise[0] > 0 or self.pose_noise[1] > 0:
            rng = np.random.default_rng(
                tf.stable_seed(self.noise_seed, *self.pose_noise, tgt.sequence, tgt.timestamp)
            )
            v = views.perturb_references(v, self.pose_noise[0], self.pose_noise[1], rng)
        meta: SampleMeta = {
            "dataset": self.dataset,
            "sequence": tgt.sequence,
            "timestamp": tgt.timestamp,
            "image_path": tgt.image_path,
        }
        return views.to_sample(v, meta)
