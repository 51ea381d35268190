"""The VOID DataModules: the release (optionally with our VIO run on it) and the synthetic world.

:class:`VoidDataModule` reads a VOID tree (:func:`vimd.data.void.index_void`); with
``vio="gtsam"`` its :meth:`~VoidDataModule.prepare_data` first runs :mod:`vimd.vio` on every
sequence and the frames take their sparse depth, validity and poses from that output.
:class:`SyntheticDataModule` generates the synthetic world in VOID layout
(:func:`vimd.synthetic.writers.void.write_void`) once per option set and reads it as VOID.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import shutil
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf

from vimd.data.datamodule import VimdDataModule
from vimd.data.frame import Frame
from vimd.data.io import DatasetError, read_pose
from vimd.data.void import VOID_DENSITIES, index_void, resolve_density_dir
from vimd.synthetic.writers.void import write_void
from vimd.vio.config import vio_config
from vimd.vio.io import open_void_sequence
from vimd.vio.run import run_and_write

log = logging.getLogger(__name__)


class VoidDataModule(VimdDataModule):
    """VOID DataModule (``conf/data/void.yaml``); see the module docstring for the layout.

    Args:
        root: the ``void_release`` folder.
        density: 150, 500 or 1500.
        vio: ``"dataset"`` or ``"gtsam"`` (see the module docstring).
        vio_root: where ``vio="gtsam"`` writes its output (``None``: ``<root>/vio_gtsam``).
        vio_options: :func:`vimd.vio.config.vio_config` options (``frontend``, ``backend``..).
        **kwargs: :class:`vimd.data.datamodule.VimdDataModule` options.
    """

    name = "void"
    allowed_densities: tuple[int, ...] | None = VOID_DENSITIES

    def __init__(
        self,
        root: str,
        density: int = 150,
        vio: str = "dataset",
        vio_root: str | None = None,
        vio_options: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        self.root = str(root)
        self.density = int(density)
        if self.allowed_densities is not None and self.density not in self.allowed_densities:
            raise ValueError(f"density must be one of {VOID_DENSITIES}, got {density}")
        if vio not in ("dataset", "gtsam"):
            raise ValueError(f"vio must be 'dataset' or 'gtsam', got {vio!r}")
        self.vio = vio
        self.vio_root = vio_root
        self.vio_options = _plain(vio_options or {})

    def vio_dir(self, sequence: str) -> Path:
        """Output folder of ``vio="gtsam"`` for ``sequence`` (keyed by the VIO options)."""
        blob = json.dumps({"density": self.density, **self.vio_options}, sort_keys=True)
        key = hashlib.sha256(blob.encode()).hexdigest()[:12]
        root = Path(self.vio_root) if self.vio_root else Path(self.root) / "vio_gtsam"
        return root / key / f"void_{self.density}" / sequence

    def _prepare_vio(self) -> None:
        """Run the VIO on every listed sequence without a finished output (``vio="gtsam"``)."""
        if self.vio != "gtsam":
            return
        cfg = vio_config(**self.vio_options)
        for split in ("train", "test"):
            for seq, frames in index_void(self.root, self.density, split).items():
                out = self.vio_dir(seq)
                if (out / "vio_summary.json").is_file():
                    continue
                log.info("running the GTSAM VIO on %s -> %s", seq, out)
                inp = open_void_sequence(Path(frames[0].image_path).parent.parent)
                tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
                shutil.rmtree(tmp, ignore_errors=True)
                run_and_write(inp, tmp, cfg)
                shutil.rmtree(out, ignore_errors=True)
                out.parent.mkdir(parents=True, exist_ok=True)
                os.rename(tmp, out)

    def _with_vio(self, sequences: dict[str, list[Frame]]) -> dict[str, list[Frame]]:
        """Frames with the sparse depth, validity and pose of the VIO output."""
        if self.vio != "gtsam":
            return sequences
        out: dict[str, list[Frame]] = {}
        for seq, frames in sequences.items():
            d = self.vio_dir(seq)
            if not (d / "vio_summary.json").is_file():
                raise DatasetError(f"{d}: no VIO output for {seq}; call prepare_data() first")
            out[seq] = []
            for f in frames:
                pose_path = d / "absolute_pose" / f"{f.timestamp}.txt"
                if not pose_path.is_file():
                    raise DatasetError(f"{pose_path}: the VIO output has no frame {f.timestamp}")
                out[seq].append(
                    replace(
                        f,
                        sparse_path=str(d / "sparse_depth" / f"{f.timestamp}.png"),
                        validity_path=str(d / "validity_map" / f"{f.timestamp}.png"),
                        pose=read_pose(pose_path),
                    )
                )
        return out

    def prepare_data(self) -> None:
        """Fail early, with the path, when the release folder or its lists are missing."""
        _, density_dir = resolve_density_dir(self.root, self.density)
        for split in ("train", "test"):
            if not (density_dir / f"{split}_image.txt").is_file():
                raise DatasetError(f"{density_dir / f'{split}_image.txt'}: list file missing")
        self._prepare_vio()

    def index_split(self, split: str) -> dict[str, list[Frame]]:
        return self._with_vio(index_void(self.root, self.density, split, self.relative_depth_root))


class SyntheticDataModule(VoidDataModule):
    """The synthetic visual-inertial world, generated once in VOID layout and read as VOID.

    :meth:`prepare_data` calls :func:`vimd.synthetic.writers.void.write_void` into
    ``<root>/<key>/`` where ``key`` hashes every generation option, so a changed option
    generates a new tree and an unchanged one is reused (a ``.vimd_complete.json`` marker is
    written last, so an interrupted generation is redone).

    Args:
        root: the folder where generated trees live (``${paths.cache_dir}/synthetic``); each
            option set gets its own ``<root>/<key>/void_release``.
        generation: keyword arguments of ``write_void`` (seed, n_train_sequences,
            n_test_sequences, n_frames, height, width, densities, world options ...).
        density: which generated density to read (must be in ``generation.densities``).
        **kwargs: :class:`vimd.data.datamodule.VimdDataModule` options (``height``/``width`` here
            are the *loader's* input resolution, independent of the generated one).
    """

    name = "synthetic"
    allowed_densities = None  # the synthetic world tracks any number of points

    def __init__(
        self,
        root: str,
        generation: dict[str, Any] | None = None,
        density: int = 150,
        **kwargs: Any,
    ) -> None:
        self.cache_root = Path(root).expanduser()
        self.generation = _plain(generation or {})
        densities = self.generation.get("densities")
        if densities is not None and int(density) not in [int(d) for d in densities]:
            raise ValueError(f"density {density} is not among the generated densities {densities}")
        super().__init__(root=str(self.tree_dir / "void_release"), density=density, **kwargs)

    @property
    def key(self) -> str:
        """Hash of the generation options (the cache key)."""
        # ``progress`` only changes the console output and ``workers`` only the speed (the
        # tree is the same for any worker count), not the data.
        options = {k: v for k, v in self.generation.items() if k not in ("progress", "workers")}
        blob = json.dumps(options, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    @property
    def tree_dir(self) -> Path:
        return self.cache_root / self.key

    def prepare_data(self) -> None:
        """Generate the VOID tree unless a complete one with the same options exists.

        The tree is written into a private temporary folder and renamed into place when
        complete, so concurrent processes (two test runs, several jobs of a sweep) never read a
        half-written tree; the loser of a race discards its copy.

        Check-and-generate runs under an exclusive lock on ``<root>/.<key>.lock``: without it a
        process could find no marker, then see the tree a concurrent process had just renamed
        into place and delete it as "incomplete". A waiting process finds the marker once the
        lock is free and generates nothing.
        """
        marker = self.tree_dir / ".vimd_complete.json"
        if marker.is_file():
            self._prepare_vio()
            return
        with _exclusive_lock(self.cache_root / f".{self.key}.lock"):
            if marker.is_file():  # generated by another process while this one waited
                self._prepare_vio()
                return
            self._generate(marker)

    def _generate(self, marker: Path) -> None:
        """Generate the tree (the caller holds the generation lock)."""
        if self.tree_dir.exists():
            log.warning("%s: incomplete synthetic tree, regenerating", self.tree_dir)
            shutil.rmtree(self.tree_dir, ignore_errors=True)
        tmp = self.cache_root / f".{self.key}.tmp-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        log.info("generating the synthetic VOID tree in %s (%s)", self.tree_dir, self.generation)
        try:
            write_void(tmp / "void_release", overwrite=True, **self.generation)
            (tmp / ".vimd_complete.json").write_text(
                json.dumps({"generation": self.generation}, default=str)
            )
            try:
                os.rename(tmp, self.tree_dir)
            except OSError:
                if not marker.is_file():  # not a lost race: a real error
                    raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        super().prepare_data()

    def index_split(self, split: str) -> dict[str, list[Frame]]:
        if not (self.tree_dir / ".vimd_complete.json").is_file():
            raise DatasetError(
                f"{self.tree_dir}: synthetic data not generated yet; call prepare_data() first"
            )
        return super().index_split(split)


@contextlib.contextmanager
def _exclusive_lock(path: Path) -> Iterator[None]:
    """An exclusive ``flock`` on ``path`` (created if needed) for the ``with`` block; released
    by the kernel if the process dies. Without ``fcntl`` (Windows) the block runs unlocked."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - POSIX only
        yield
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+b") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def _plain(obj: Any) -> Any:
    """OmegaConf containers -> plain dicts/lists (hashable as JSON, passable as kwargs)."""
    if isinstance(obj, (DictConfig, ListConfig)):
        return OmegaConf.to_container(obj, resolve=True)
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj
