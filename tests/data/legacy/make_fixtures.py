"""Make the legacy-refiner fixtures of tests/test_legacy_checkpoints.py with the code of 3b1dba3.

Run from a checkout of commit 3b1dba3 (the flat 45-key ``VIMDRefiner``), e.g.::

    git worktree add --detach /tmp/legacy 3b1dba3
    cd /tmp/legacy && PYTHONPATH=$PWD/src OMP_NUM_THREADS=1 \\
        python <this tree>/tests/data/legacy/make_fixtures.py <this tree>/tests/data/legacy

For each of today's refiner configs (``model=vimd_fast`` as the accuracy benchmark composes it,
the old full-size ``model=vimd`` and ``model=vimd_paper``; a 32x48 working size, for the two
with a feature cost timm's tiny ``test_resnet`` trunk and a 32-channel GRU so the files stay
small) it writes ``<name>.yaml`` (the resolved flat ``model.net`` config, as a checkpoint
stores it), ``<name>.safetensors`` (the state dict of a seeded refiner whose zero-initialised
output layers and BatchNorm statistics are perturbed, else the outputs equal the base; its
weights are rounded to float16 before the outputs are computed and stored as float16, so the
file is half the size and loads exactly) and
``<name>_io.safetensors`` (fixed inputs and the eval-mode outputs of ``forward``).

With ``--lightning`` it also trains a tiny ``model=vimd_fast`` run with ``train.py`` on the
embedded synthetic world (two steps) and writes its last checkpoint, without optimizer states,
as ``vimd_fast_run.ckpt``.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf
from safetensors.torch import save_file

from vimd.workflow.runtime import compose_config

WORKING = [
    "model.net.working_hw=[32,48]",
    "model.net.hidden_dim=16",
    "model.net.context_dim=8",
    "model.net.proj_dim=8",
    "model.net.head_dim=8",
    "model.net.context_width=8",
]
SMALL = ["model.net.feature_model=test_resnet", "model.net.feature_dim=16"]
CONFIGS = {
    "vimd_fast": ["experiment=synthetic_benchmark", "model=vimd_fast", *WORKING],
    "vimd_large": ["model=vimd", *WORKING, *SMALL],
    "vimd_paper": ["model=vimd_paper", *WORKING, *SMALL],
}
NATIVE_HW = (36, 52)


def inputs(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    b, r, (h, w) = 1, 2, NATIVE_HW
    depth = 0.5 + 3.0 * torch.rand(b, 1, h, w, generator=g)
    f = 0.8 * w
    K = torch.tensor([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
    T = torch.eye(4).expand(b, r, 4, 4).clone()
    T[:, 0, 0, 3], T[:, 1, 0, 3], T[:, 1, 1, 3] = 0.06, -0.05, 0.02
    raw = torch.exp(0.3 * (2.0 * torch.rand(b, 1, h, w, generator=g) - 1.0))
    return {
        "image": torch.rand(b, 3, h, w, generator=g),
        "ga_inv": 1.0 / depth,
        "scaffold": torch.rand(b, 1, h, w, generator=g),
        "K": K.expand(b, 3, 3).clone(),
        "ref_images": torch.rand(b, r, 3, h, w, generator=g),
        "T_ref_tgt": T,
        "scaffold_raw": raw,
        "knots": torch.where(torch.rand(raw.shape, generator=g) < 0.05, raw, 0.0),
    }


def perturb(net: torch.nn.Module, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in net.named_parameters():
            if name.endswith("head.out.weight") or name.endswith("head.out.bias"):
                p.copy_(0.05 * torch.randn(p.shape, generator=g))
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.copy_(0.1 * torch.randn(m.running_mean.shape, generator=g))
                m.running_var.copy_(0.5 + torch.rand(m.running_var.shape, generator=g))


def make_refiner(name: str, overrides: list[str], out: Path, conf_dir: Path) -> None:
    cfg = compose_config("train", overrides, conf_dir=conf_dir)
    net_cfg = OmegaConf.create(OmegaConf.to_container(cfg.model.net, resolve=True))
    torch.manual_seed(0)
    net = instantiate(net_cfg)
    perturb(net, 1)
    with torch.no_grad():  # weights float16-exact, so they are stored as float16 losslessly
        for t in net.state_dict().values():
            if t.is_floating_point():
                t.copy_(t.half().float())
    net.eval()
    x = inputs()
    with torch.no_grad():
        pred = net(
            x["image"],
            x["ga_inv"],
            x["scaffold"],
            x["K"],
            x["ref_images"],
            x["T_ref_tgt"],
            scaffold_raw=x["scaffold_raw"],
            knots=x["knots"],
        )
    io = {f"input.{k}": v for k, v in x.items()}
    io["output.inv_depth"] = pred.inv_depth[-1]
    io["output.inv_depth_lowres"] = torch.stack(pred.inv_depth_lowres)
    if pred.log_var is not None:
        io["output.log_var"] = pred.log_var[-1]
    (out / f"{name}.yaml").write_text(OmegaConf.to_yaml(net_cfg))
    state = {
        k: (v.half() if v.is_floating_point() else v).contiguous()
        for k, v in net.state_dict().items()
    }
    save_file(state, str(out / f"{name}.safetensors"))
    save_file({k: v.contiguous() for k, v in io.items()}, str(out / f"{name}_io.safetensors"))
    print(name, sum(v.numel() for v in state.values()), "weights")


def make_lightning(out: Path, repo: Path) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        cmd = [
            sys.executable,
            "train.py",
            "model=vimd_fast",
            "trainer=cpu",
            "logger=none",
            "model.net.working_hw=[48,64]",
            "model.net.context_width=8",
            "model.net.hidden_dim=16",
            "model.net.context_dim=8",
            "data.generation.height=48",
            "data.generation.width=64",
            "data.generation.n_frames=12",
            "data.generation.n_train_sequences=2",
            "data.generation.n_test_sequences=1",
            "data.generation.progress=false",
            "data.batch_size=2",
            "data.num_workers=0",
            "trainer.max_epochs=1",
            "trainer.limit_train_batches=2",
            "trainer.limit_val_batches=1",
            "trainer.num_sanity_val_steps=0",
            "test=false",
            f"paths.root_dir={tmp}",
            f"paths.data_dir={tmp}/data",
            f"paths.cache_dir={tmp}/cache",
            f"hydra.run.dir={run}",
        ]
        subprocess.run(cmd, cwd=repo, check=True)
        ckpt = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True, map_location="cpu")
        for key in ("optimizer_states", "lr_schedulers", "loops", "callbacks"):
            ckpt.pop(key, None)
        torch.save(ckpt, out / "vimd_fast_run.ckpt")
        print("lightning checkpoint keys", sorted(ckpt))


def main() -> None:
    out = Path(sys.argv[1]).resolve()
    repo = Path.cwd()
    for name, overrides in CONFIGS.items():
        make_refiner(name, overrides, out, repo / "conf")
    if "--lightning" in sys.argv:
        make_lightning(out, repo)


if __name__ == "__main__":
    main()
