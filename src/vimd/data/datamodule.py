"""The LightningDataModule every vimd dataset shares: options, splits, loaders, eval switches.

A dataset format subclasses :class:`VimdDataModule` and implements :meth:`index_split`
(``"train"`` / ``"test"`` -> ``{sequence: [Frame, ...]}``); the base class builds
:class:`vimd.data.dataset.MultiViewDataset` objects from it, carves validation
(:func:`vimd.data.splits.split_validation`) and serves the DataLoaders with
:func:`vimd.data.sample.collate_samples`.
"""

from __future__ import annotations

import logging
from typing import Any, Literal

import lightning as L
from torch.utils.data import DataLoader

from vimd.data import transforms as tf
from vimd.data.dataset import MultiViewDataset
from vimd.data.frame import Frame
from vimd.data.references import Targets
from vimd.data.sample import collate_samples
from vimd.data.splits import split_validation
from vimd.data.views import RelativeDepthMode, ViewOptions

log = logging.getLogger(__name__)


def _int_option(name: str, value: Any, minimum: int, key: str = "data") -> int | None:
    """``value`` as an int >= ``minimum`` (``None`` stays ``None``), else a ValueError naming
    ``<key>.<name>``: ``data.height=0`` must not silently mean "native size"."""
    if value is None:
        return None
    try:
        if isinstance(value, bool) or float(value) != int(float(value)):
            raise ValueError
        number = int(float(value))
    except (TypeError, ValueError, OverflowError):
        raise ValueError(
            f"{key}.{name}={value!r} is not an integer; give a whole number >= {minimum}"
        ) from None
    if number < minimum:
        raise ValueError(
            f"{key}.{name}={number} must be >= {minimum}"
            + ("; use null for the native size" if name in ("height", "width") else "")
        )
    return number


class VimdDataModule(L.LightningDataModule):
    """Shared LightningDataModule: options, splits, dataloaders, eval-time switches.

    Subclasses implement :meth:`index_split` (``"train"`` / ``"test"`` -> sequences of frames)
    and may override :meth:`prepare_data`.

    Args:
        height, width: input resolution (``None``: native); K is rescaled to match.
        crop_height, crop_width: centred crop applied before resizing (``None``: none).
        batch_size, num_workers, persistent_workers, pin_memory: DataLoader options.
        references: reference offsets (default ``[-1, 1]``).
        min_translation: keyframe filter threshold in metres (0.10).
        max_translation, max_rotation_deg: skip targets whose references are farther.
        train_targets, eval_targets: ``"keyframes"`` or ``"all"`` (see :mod:`vimd.data.references`).
        reference_fallback: for ``"all"``, take missing references from the other direction.
        reduction: percent of valid sparse points dropped (seeded per sample; all splits).
        reduction_seed: seed of the reduction.
        pose_noise_translation, pose_noise_rotation_deg: test-time reference-pose noise.
        augmentation: dict of :class:`vimd.data.transforms.AugmentConfig` fields plus
            ``enabled`` (train split only).
        sparse_min_depth, sparse_max_depth: valid sparse range (0.2, 5.0) m.
        gt_min_depth, gt_max_depth: valid ground-truth range (0.2, 5.0) m.
        sparse_outlier_m: drop sparse points off GT by more than this (``None``: off).
        load_relative_depth: ``auto`` (when the file exists), ``true`` (required), ``false``.
        relative_depth_root: folder mirroring the dataset's relative paths with
            ``relative_depth/<name>.npy`` priors (``None``: next to the images).
        on_invalid: ``error`` or ``skip`` for frames that fail to load.
        val_split: ``sequence``, ``frames``, ``test`` (validate on the test split) or ``none``.
        val_fraction: the fraction for ``sequence``/``frames``.
        seed: seed of the validation carve and of per-sample test noise.
    """

    name = "base"

    def __init__(
        self,
        *,
        height: int | None = None,
        width: int | None = None,
        crop_height: int | None = None,
        crop_width: int | None = None,
        batch_size: int = 4,
        num_workers: int = 0,
        persistent_workers: bool = False,
        pin_memory: bool = False,
        references: list[int] | tuple[int, ...] = (-1, 1),
        min_translation: float = 0.10,
        max_translation: float | None = None,
        max_rotation_deg: float | None = None,
        train_targets: Targets = "keyframes",
        eval_targets: Targets = "all",
        reference_fallback: bool = True,
        reduction: float = 0.0,
        reduction_seed: int = 0,
        pose_noise_translation: float = 0.0,
        pose_noise_rotation_deg: float = 0.0,
        augmentation: dict[str, Any] | None = None,
        sparse_min_depth: float = 0.2,
        sparse_max_depth: float = 5.0,
        gt_min_depth: float = 0.2,
        gt_max_depth: float = 5.0,
        sparse_outlier_m: float | None = None,
        load_relative_depth: RelativeDepthMode | bool = "auto",
        relative_depth_root: str | None = None,
        on_invalid: Literal["error", "skip"] = "error",
        val_split: str = "sequence",
        val_fraction: float = 0.1,
        seed: int = 0,
    ) -> None:
        super().__init__()
        # Options arrive as typed on the command line (`data.batch_size=abc` is a string):
        # each is checked here so the error names the key instead of `int()`'s message.
        height, width = _int_option("height", height, 1), _int_option("width", width, 1)
        crop_height = _int_option("crop_height", crop_height, 1)
        crop_width = _int_option("crop_width", crop_width, 1)
        batch_size = _int_option("batch_size", batch_size, 1)
        num_workers = _int_option("num_workers", num_workers, 0)
        self.batch_size = int(batch_size)
        self.num_workers = int(num_workers)
        self.persistent_workers = bool(persistent_workers) and self.num_workers > 0
        self.pin_memory = bool(pin_memory)
        self.references = [int(o) for o in references]
        self.min_translation = float(min_translation)
        self.max_translation = max_translation
        self.max_rotation_deg = max_rotation_deg
        self.train_targets: Targets = train_targets
        self.eval_targets: Targets = eval_targets
        self.reference_fallback = bool(reference_fallback)
        self.reduction = float(reduction)
        self.reduction_seed = int(reduction_seed)
        self.pose_noise = (float(pose_noise_translation), float(pose_noise_rotation_deg))
        aug = dict(augmentation or {})
        self.augment_enabled = bool(aug.pop("enabled", True))
        self.augment_config = tf.AugmentConfig(**aug)
        mode = load_relative_depth
        if isinstance(mode, bool):
            mode = "true" if mode else "false"
        if str(mode).lower() not in ("auto", "true", "false"):
            raise ValueError(
                f"load_relative_depth must be auto|true|false, got {load_relative_depth!r}"
            )
        self.relative_depth_root = relative_depth_root
        if on_invalid not in ("error", "skip"):
            raise ValueError(f"on_invalid must be 'error' or 'skip', got {on_invalid!r}")
        self.options = ViewOptions(
            height=height,
            width=width,
            crop_height=crop_height,
            crop_width=crop_width,
            sparse_min_depth=float(sparse_min_depth),
            sparse_max_depth=float(sparse_max_depth),
            gt_min_depth=float(gt_min_depth),
            gt_max_depth=float(gt_max_depth),
            sparse_outlier_m=sparse_outlier_m,
            load_relative_depth=str(mode).lower(),  # type: ignore[arg-type]
            on_invalid=on_invalid,
        )
        if val_split not in ("sequence", "frames", "test", "none"):
            raise ValueError(f"val_split must be sequence|frames|test|none, got {val_split!r}")
        self.val_split = val_split
        self.val_fraction = float(val_fraction)
        self.seed = int(seed)
        self.datasets: dict[str, MultiViewDataset] = {}

    # -- to implement ------------------------------------------------------------------------

    def index_split(self, split: str) -> dict[str, list[Frame]]:
        """``{sequence: [Frame, ...]}`` of the ``"train"`` or ``"test"`` split."""
        raise NotImplementedError

    # -- datasets ------------------------------------------------------------------------------

    def _make(self, sequences: dict[str, list[Frame]], train: bool) -> MultiViewDataset:
        ds = self._new_dataset(sequences, train)
        if not train and self.options.on_invalid == "skip":
            ds.drop_invalid()
        return ds

    def _new_dataset(self, sequences: dict[str, list[Frame]], train: bool) -> MultiViewDataset:
        return MultiViewDataset(
            sequences,
            dataset=self.name,
            references=self.references,
            min_translation=self.min_translation,
            targets=self.train_targets if train else self.eval_targets,
            reference_fallback=self.reference_fallback,
            max_translation=self.max_translation,
            max_rotation_deg=self.max_rotation_deg,
            options=self.options,
            augment=self.augment_config if (train and self.augment_enabled) else None,
            reduction=self.reduction,
            reduction_seed=self.reduction_seed,
            pose_noise=(0.0, 0.0) if train else self.pose_noise,
            noise_seed=self.seed,
        )

    def setup(self, stage: str | None = None) -> None:
        """Build the datasets a stage needs (``fit``, ``validate``, ``test``, ``predict``)."""
        need_fit = stage in (None, "fit", "validate")
        if need_fit and "train" not in self.datasets:
            train = self.index_split("train")
            if self.val_split in ("sequence", "frames"):
                train, val = split_validation(train, self.val_split, self.val_fraction, self.seed)
                if val:
                    self.datasets["val"] = self._make(val, train=False)
            self.datasets["train"] = self._make(train, train=True)
        if (
            stage in (None, "test", "predict") or self.val_split == "test"
        ) and "test" not in self.datasets:
            self.datasets["test"] = self._make(self.index_split("test"), train=False)
        if self.val_split == "test" and "test" in self.datasets:
            self.datasets["val"] = self.datasets["test"]

    def unaugmented_dataset(self, split: str) -> MultiViewDataset:
        """Every frame of the ``"train"`` (held-out validation sequences included) or ``"test"``
        split as evaluation sees frames: no augmentation, the evaluation targets, no pose
        noise; the frames an int8 graph is calibrated on (``eval.calibration``)."""
        if split not in ("train", "test"):
            raise ValueError(f"{self.name}: split {split!r}; expected train or test")
        if split == "test":
            self.setup("test")
            return self.datasets["test"]
        ds = self._new_dataset(self.index_split("train"), train=False)
        ds.pose_noise = (0.0, 0.0)
        return ds

    def set_reduction(self, percent: float) -> None:
        """Drop ``percent`` % of valid sparse points in every split from now on (seeded)."""
        if not 0.0 <= percent <= 100.0:
            raise ValueError(f"reduction must be in [0, 100], got {percent}")
        self.reduction = float(percent)
        for ds in {id(d): d for d in self.datasets.values()}.values():
            ds.reduction = self.reduction
            if ds.evaluation:  # another level may fail other frames: check again
                ds.drop_invalid()

    def set_pose_noise(self, translation_m: float, rotation_deg: float) -> None:
        """Perturb evaluation reference poses by up to these magnitudes (seeded per sample)."""
        if translation_m < 0 or rotation_deg < 0:
            raise ValueError(f"pose noise must be >= 0, got {translation_m}, {rotation_deg}")
        self.pose_noise = (float(translation_m), float(rotation_deg))
        for split, ds in self.datasets.items():
            if split != "train":
                ds.pose_noise = self.pose_noise

    def _loader(self, split: str, shuffle: bool) -> DataLoader:
        if split not in self.datasets:
            self.setup({"train": "fit", "val": "validate"}.get(split, "test"))
        if split not in self.datasets:
            raise RuntimeError(
                f"{self.name}: no {split!r} split (val_split={self.val_split!r}, "
                f"val_fraction={self.val_fraction})"
            )
        return DataLoader(
            self.datasets[split],
            batch_size=self.batch_size,
            shuffle=shuffle,
            num_workers=self.num_workers,
            persistent_workers=self.persistent_workers,
            pin_memory=self.pin_memory,
            collate_fn=collate_samples,
            drop_last=False,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader | list:
        if self.val_split == "none":
            return []
        if "val" not in self.datasets:
            self.setup("validate")
        if "val" not in self.datasets:
            # e.g. a single training sequence with val_split=sequence: nothing to hold out.
            log.warning(
                "%s: no validation split (val_split=%s, val_fraction=%s); validation is skipped",
                self.name,
                self.val_split,
                self.val_fraction,
            )
            return []
        return self._loader("val", shuffle=False)

    def test_dataloader(self, reduction: float | None = None) -> DataLoader:
        """Test loader; ``reduction`` (percent) overrides the sparse reduction for it."""
        if reduction is not None:
            self.set_reduction(reduction)
        return self._loader("test", shuffle=False)

    def predict_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)
