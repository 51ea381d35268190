"""Streaming inference over frame sequences: every frame's features are computed once.

:class:`StreamingRefiner` runs a :class:`vimd.models.refiner.VIMDRefiner` frame by frame and
keeps the feature maps of recent frames, so a sliding window never re-encodes a frame (the
batched path encodes each reference again for every target that uses it: three encoder passes
per frame with two references instead of one). :func:`stream_sequences` drives a whole
:class:`vimd.data.dataset.MultiViewDataset` through a trained :class:`DepthModule` this way;
``vimd-infer --streaming`` uses it.

A frame's references are then the most recent *past* frames in the cache (preferring those at
least ``min_baseline`` metres away), not the dataset's ``references`` offsets: a robot or a
headset has no future frames. The predictions therefore differ from the batched path's wherever
the two choose different references.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterator

import torch

from vimd.data.dataset import MultiViewDataset
from vimd.data.sample import collate_samples
from vimd.models.depth_module import BatchOutput, DepthModule
from vimd.models.prediction import DepthPrediction
from vimd.models.refiner import VIMDRefiner
from vimd.ops.geometry import invert_pose
from vimd.workflow.runtime import to_device

# A frame as VIMDRefiner.encode_frames returns it: features and patch channels (or None).
FrameCodes = tuple[torch.Tensor, torch.Tensor | None]


class StreamingRefiner:
    """Run a :class:`VIMDRefiner` over a frame sequence, encoding every frame once.

    Each frame's feature map is computed on first use and kept in an LRU cache of
    ``cache_size`` frames; the references of a frame are taken from the cached past frames
    (most recent first, preferring those at least ``min_baseline`` metres away), so a
    sliding window never re-encodes a frame.

    Args:
        refiner: the trained model (put in eval mode by this class).
        cache_size: past frames kept.
        num_refs: references per frame (``None``: ``refiner.num_refs``).
        min_baseline: preferred minimum camera distance (m) between target and reference.
        fuse: run a BatchNorm-folded copy (:meth:`VIMDRefiner.fused_for_inference`; later
            weight changes of ``refiner`` are then not seen) instead of ``refiner`` itself.
    """

    def __init__(
        self,
        refiner: VIMDRefiner,
        cache_size: int = 8,
        num_refs: int | None = None,
        min_baseline: float = 0.0,
        fuse: bool = True,
    ) -> None:
        if refiner.update is None:
            raise ValueError("StreamingRefiner needs a refiner with iterations > 0")
        self.refiner = refiner.fused_for_inference() if fuse else refiner.eval()
        self.cache_size = max(int(cache_size), 1)
        self.num_refs = refiner.num_refs if num_refs is None else num_refs
        self.min_baseline = min_baseline
        # frame id -> ((features, unpacked patch channels or None), T_world_cam)
        self.cache: OrderedDict[object, tuple[FrameCodes, torch.Tensor]] = OrderedDict()
        self.num_encoded = 0  # feature-encoder calls, for tests and profiling
        self._next_id = 0

    def reset(self) -> None:
        """Forget all cached frames (new sequence)."""
        self.cache.clear()

    def features(self, frame_id: object, image: torch.Tensor) -> FrameCodes:
        """Cached :meth:`VIMDRefiner.encode_frames` of ``image (B, 3, H, W)``: the features
        ``(B, C, h, w)`` and the patch channels ``(B, P, H_w, W_w)`` (or ``None``); encoded
        only on a miss."""
        if frame_id in self.cache:
            self.cache.move_to_end(frame_id)
            return self.cache[frame_id][0]
        self.num_encoded += 1
        return self.refiner.encode_frames(self.refiner.prepare_image(image))

    def _select_refs(self, T_world_cam: torch.Tensor, exclude: object) -> list[object]:
        past = [k for k in reversed(self.cache) if k != exclude]  # most recent first
        pos = T_world_cam[..., :3, 3]
        far = [
            k
            for k in past
            if (self.cache[k][1][..., :3, 3] - pos).norm(dim=-1).min() >= self.min_baseline
        ]
        near = [k for k in past if k not in far]
        return (far + near)[: self.num_refs]

    @torch.no_grad()
    def step(
        self,
        image: torch.Tensor,
        ga_inv: torch.Tensor,
        scaffold: torch.Tensor,
        K: torch.Tensor,
        T_world_cam: torch.Tensor,
        frame_id: object | None = None,
        iters: int | None = None,
        *,
        scaffold_raw: torch.Tensor | None = None,
        knots: torch.Tensor | None = None,
    ) -> DepthPrediction:
        """Refine one frame of the stream.

        Args:
            image: ``(B, 3, H, W)`` RGB in [0, 1] (usually B = 1).
            ga_inv: ``(B, 1, H, W)`` GA inverse depth.
            scaffold: ``(B, 1, H, W)`` scaffold in [0, 1].
            K: ``(B, 3, 3)`` intrinsics at ``(H, W)``.
            T_world_cam: ``(B, 4, 4)`` camera-to-world pose of this frame (VIO).
            frame_id: key of this frame in the cache (default: a running counter).
            iters: refinement iterations (``None``: the refiner's).
            scaffold_raw: ``(B, 1, H, W)`` the un-normalised scaffold (see
                :meth:`VIMDRefiner.forward`).
            knots: ``(B, 1, H, W)`` knot ratios (see :meth:`VIMDRefiner.forward`).

        Returns:
            the frame's :class:`DepthPrediction`.
        """
        if frame_id is None:
            frame_id = self._next_id
        self._next_id += 1
        codes = self.features(frame_id, image)
        f_tgt, d_tgt = codes
        refs = self._select_refs(T_world_cam, frame_id)
        ref_codes = [self.cache[k][0] for k in refs]
        f_refs = _stack_refs([f for f, _ in ref_codes], f_tgt)
        descriptors = None
        if d_tgt is not None:  # the same refiner encoded every cached frame
            descriptors = (d_tgt, _stack_refs([d for _, d in ref_codes if d is not None], d_tgt))
        # T_ref_tgt = inv(T_world_ref) @ T_world_tgt, (B, R, 4, 4)
        T = _stack_refs([invert_pose(self.cache[k][1]) @ T_world_cam for k in refs], T_world_cam)
        pred = self.refiner.refine(
            ga_inv,
            scaffold,
            K,
            f_tgt,
            f_refs,
            T,
            iters,
            scaffold_raw=scaffold_raw,
            knots=knots,
            descriptors=descriptors,
        )
        self.cache[frame_id] = (codes, T_world_cam)
        self.cache.move_to_end(frame_id)
        while len(self.cache) > self.cache_size:
            self.cache.popitem(last=False)
        return pred


def _stack_refs(per_ref: list[torch.Tensor], like: torch.Tensor) -> torch.Tensor:
    """``R`` tensors shaped like ``like (B, ...)`` -> ``(B, R, ...)``, also for ``R = 0`` (the
    first frame of a stream)."""
    if not per_ref:
        return like.new_zeros(like.shape[0], 0, *like.shape[1:])
    return torch.stack(per_ref, dim=1)


def stream_sequences(
    module: DepthModule,
    dataset: MultiViewDataset,
    *,
    iters: int | None = None,
    cache_size: int = 4,
    min_baseline: float = 0.10,
    fuse: bool = True,
    device: torch.device | str = "cpu",
) -> Iterator[tuple[dict, BatchOutput]]:
    """Predict every target of ``dataset`` in order, one frame at a time, through a
    :class:`StreamingRefiner` (the cache is reset at each new sequence).

    Args:
        module: a trained vimd :class:`DepthModule` whose ``net`` is a :class:`VIMDRefiner`
            with ``iterations > 0``.
        dataset: the frames, in sequence and time order (its references are not used: build it
            with ``references=()`` so they are not read).
        iters: refinement iterations (``None``: the module's, else the net's).
        cache_size, min_baseline, fuse: see :class:`StreamingRefiner`.
        device: where the model runs.

    Yields:
        ``(batch, output)`` per frame: the collated one-sample batch (on ``device``) and its
        :class:`BatchOutput` (predictions clamped like :meth:`DepthModule.forward_batch`).
    """
    if not isinstance(module.net, VIMDRefiner):
        raise ValueError(
            f"streaming needs the vimd refiner; the {module.method_name!r} model has "
            f"{type(module.net).__name__} (run it without streaming)"
        )
    if module.use_gt_poses:
        raise ValueError("streaming uses the frames' VIO poses; the model has use_gt_poses=True")
    stream = StreamingRefiner(
        module.net, cache_size=cache_size, min_baseline=min_baseline, fuse=fuse
    )
    iters = module.iterations if iters is None else iters
    sequence = None
    for index, (frame, _) in enumerate(dataset.items):
        if frame.sequence != sequence:
            stream.reset()
            sequence = frame.sequence
        batch = to_device(collate_samples([dataset[index]]), device)
        rel_inv, aligned = module.align_prior(batch)
        pose = torch.as_tensor(frame.pose, dtype=torch.float32, device=batch["K"].device)
        pred = stream.step(
            batch["image"],
            aligned.ga_inv,
            aligned.scaffold,
            batch["K"],
            pose[None],
            frame_id=(frame.sequence, frame.timestamp),
            iters=iters,
            scaffold_raw=aligned.scaffold_raw,
            knots=aligned.knots,
        )
        pred = module.checked_prediction(pred, batch)
        out = BatchOutput(
            rel_inv, aligned.ga_inv, aligned.scaffold, aligned.scaffold_raw, pred, aligned.fit
        )
        yield batch, out
