"""Running M members x passes over clouds cheaply: shared quantisation, and a descriptor cache.

Two things make an ensemble of 5 or 5 dropout passes cost less than 5 networks:

* **Shared preparation.** A sparse-voxel network spends much of its time quantising the cloud and
  building kernel maps (which voxel meets which under every kernel offset). Those depend on the
  cloud and the quantisation step, not on the weights, so members with the same
  `prepare_signature` get one `prepare(clouds)` per batch and each runs `forward_prepared(x)`.
* **A descriptor cache.** Descriptors are stored per member checkpoint, set and ualpr code
  (`<cache>/<checkpoint hash>/<set hash>-code<code hash>.npz`), so re-evaluating a method, or
  evaluating a new method that reuses a member (PPE and STUN start from a standard run), runs
  no network again.

Stochastic passes (MC Dropout) draw their masks from a generator seeded by (seed, member, pass,
batch), so the same call gives the same descriptors whether or not other members were cached.
"""

from __future__ import annotations

import contextlib
import hashlib
import zipfile
import zlib
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ualpr.embeddings import Embeddings
from ualpr.fileio import atomic_path
from ualpr.reproducibility import prepare_cpu_math

_DROPOUT_TYPES = (nn.modules.dropout._DropoutNd,)


# --------------------------------------------------------------------------- signatures, hashes
def prepare_signature(net: nn.Module) -> Any:
    """What must agree for two networks to share one `prepare` output (None: cannot share).

    A network may define `prepare_signature()` itself (wrappers delegate to their backbone);
    otherwise it is the class and its `quantization_step`.
    """
    if not (callable(getattr(net, "prepare", None))
            and callable(getattr(net, "forward_prepared", None))):
        return None
    own = getattr(net, "prepare_signature", None)
    if callable(own):
        return own()
    return (type(net).__qualname__, getattr(net, "quantization_step", None))


def module_fingerprint(net: nn.Module) -> str:
    """A hash of a network's class and every parameter and buffer: the cache key of a checkpoint.

    Hashing the weights, not a file, keys the cache correctly however the network was loaded.
    """
    h = hashlib.sha256(type(net).__qualname__.encode())
    for name, tensor in sorted(net.state_dict().items()):
        t = tensor.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        if t.numel():
            h.update(t.view(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def paths_fingerprint(root: str | Path, paths: Sequence[str]) -> str:
    """A hash of a set's root folder and its ordered relative paths."""
    h = hashlib.sha256(str(Path(root).resolve()).encode())
    for p in paths:
        h.update(b"\0" + p.encode())
    return h.hexdigest()


# --------------------------------------------------------------------------- stochastic passes
@contextlib.contextmanager
def mc_dropout(nets: Sequence[nn.Module], active: bool) -> Iterator[None]:
    """Every network in eval mode, and, when `active`, only its dropout modules stochastic.

    Batch norm keeps its running statistics: MC Dropout samples the dropout masks, nothing else.
    """
    modes = [[(m, m.training) for m in net.modules()] for net in nets]
    try:
        for net in nets:
            net.eval()
            if active:
                for m in net.modules():
                    if isinstance(m, _DROPOUT_TYPES):
                        m.train()
        yield
    finally:
        for saved in modes:
            for m, training in saved:
                m.training = training


def _deterministic_roots(net: nn.Module) -> list[nn.Module]:
    """The largest submodules holding no active dropout: the same input gives the same output."""
    roots: list[nn.Module] = []

    def has_dropout(m: nn.Module) -> bool:
        return any(isinstance(d, _DROPOUT_TYPES) and d.p > 0 for d in m.modules())

    def callable_module(m: nn.Module) -> bool:  # ModuleList / ModuleDict are never called
        return type(m).forward is not nn.Module.forward

    def visit(m: nn.Module) -> None:
        for child in m.children():
            if not has_dropout(child) and callable_module(child):
                roots.append(child)
            elif not isinstance(child, _DROPOUT_TYPES):
                visit(child)

    if has_dropout(net):
        visit(net)
    return roots


@contextlib.contextmanager
def shared_deterministic_prefix(nets: Sequence[nn.Module]) -> Iterator[Callable[[], None]]:
    """Within the block, a dropout-free submodule called again with the very same input objects
    returns its earlier output instead of recomputing it.

    MC Dropout passes over one prepared batch are identical up to the first dropout module, so
    with this the second and later passes run only what follows dropout (for MinkLoc3D: the FPN
    top-down step and pooling), not the whole network. Inputs are matched by identity and kept
    alive while cached, so a match is the same tensor, not a recycled id. Yields `clear`, to call
    between batches. Only for inference (under `torch.no_grad`), with the network in eval mode
    apart from its dropout modules.
    """
    cache: dict[tuple[int, ...], tuple[Any, Any]] = {}
    patched: list[tuple[nn.Module, Any]] = []

    def wrap(module: nn.Module) -> None:
        original = module.forward

        def forward(*args: Any, **kwargs: Any) -> Any:
            key = (id(module), *map(id, args), *(id(v) for v in kwargs.values()),
                   hash(tuple(kwargs)))
            hit = cache.get(key)
            if hit is not None:
                return hit[1]
            out = original(*args, **kwargs)
            cache[key] = ((args, kwargs), out)
            return out

        patched.append((module, module.__dict__.get("forward")))
        module.forward = forward  # type: ignore[method-assign]

    try:
        for net in nets:
            for m in _deterministic_roots(net):
                wrap(m)
        yield cache.clear
    finally:
        for m, own in reversed(patched):
            if own is None:
                del m.forward  # back to the class's method
            else:
                m.forward = own
        cache.clear()


def _pass_seed(seed: int, member_key: int, pass_index: int, batch_index: int) -> int:
    h = hashlib.sha256(f"{seed}:{member_key}:{pass_index}:{batch_index}".encode())
    return int.from_bytes(h.digest()[:7], "little")


def _split(out: torch.Tensor | tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, Any]:
    if isinstance(out, tuple):
        return out[0], out[1]
    return out, None


# --------------------------------------------------------------------------- the embedding loop
def _run_batches(
    members: Sequence[nn.Module],
    batches: Iterator[torch.Tensor],
    passes: int,
    stochastic: bool,
    seed: int,
    device: torch.device,
    member_keys: Sequence[int],
) -> list[tuple[list[torch.Tensor], list[torch.Tensor | None]]]:
    """For each member: (per pass, per batch) means and variances, sharing `prepare` per batch."""
    prepare_cpu_math()
    groups: dict[Any, list[int]] = {}
    for i, m in enumerate(members):
        sig = prepare_signature(m)
        groups.setdefault(("own", i) if sig is None else ("shared", sig), []).append(i)
    means: list[list[list[torch.Tensor]]] = [[[] for _ in range(passes)] for _ in members]
    variances: list[list[list[Any]]] = [[[] for _ in range(passes)] for _ in members]
    n_passes = passes if stochastic else 1
    share = shared_deterministic_prefix(members if stochastic and passes > 1 else [])
    with torch.no_grad(), mc_dropout(members, stochastic), share as clear_shared:
        for b, clouds in enumerate(batches):
            clear_shared()
            clouds = clouds.to(device=device, dtype=torch.float32)
            for (kind, _), idx in groups.items():
                prepared = members[idx[0]].prepare(clouds) if kind == "shared" else None
                for i in idx:
                    net = members[i]
                    for p in range(n_passes):
                        if stochastic:
                            torch.manual_seed(_pass_seed(seed, member_keys[i], p, b))
                        out = net(clouds) if prepared is None else net.forward_prepared(prepared)
                        mean, var = _split(out)
                        means[i][p].append(mean.float().cpu())
                        variances[i][p].append(None if var is None else var.float().cpu())
    result = []
    for i in range(len(members)):
        m_pass = [torch.cat(means[i][p]) for p in range(n_passes)]
        v_pass = [None if any(v is None for v in variances[i][p]) else torch.cat(variances[i][p])
                  for p in range(n_passes)]
        if not stochastic and passes > 1:  # deterministic network: every pass is the same
            m_pass, v_pass = m_pass * passes, v_pass * passes
        result.append((m_pass, v_pass))
    return result


def _stack(per_member: Sequence[tuple[list[torch.Tensor], list[Any]]]) -> Embeddings:
    means = [m for ms, _ in per_member for m in ms]
    vars_ = [v for _, vs in per_member for v in vs]
    if any(v is None for v in vars_):
        if not all(v is None for v in vars_):
            raise ValueError("members disagree: some return a variance and some do not")
        return Embeddings(torch.stack(means))
    return Embeddings(torch.stack(means), torch.stack(vars_))


def _batches(clouds: torch.Tensor, batch_size: int) -> Iterator[torch.Tensor]:
    for s in range(0, len(clouds), batch_size):
        yield clouds[s:s + batch_size]


def member_keys_of(members: Sequence[nn.Module]) -> list[int]:
    """Per member, a number from its weights that seeds its stochastic passes."""
    return [int(module_fingerprint(m)[:12], 16) for m in members]


def embed_clouds(
    members: Sequence[nn.Module],
    clouds: torch.Tensor,
    *,
    passes: int = 1,
    stochastic: bool = False,
    seed: int = 0,
    batch_size: int = 16,
    device: str | torch.device = "cpu",
    member_keys: Sequence[int] | None = None,
) -> Embeddings:
    """Embeddings (len(members) * passes, N, L) of clouds (N, P, 3), member-major.

    `member_keys` (from `member_keys(members)`) seed stochastic passes per member; pass them in
    when embedding often (hashing the weights every call would cost more than a pass).
    """
    if clouds.ndim != 3 or clouds.shape[-1] != 3:
        raise ValueError(f"clouds must be (N, P, 3), got {tuple(clouds.shape)}")
    if member_keys is not None:
        keys = list(member_keys)
    else:
        keys = member_keys_of(members) if stochastic else [0] * len(members)
    per_member = _run_batches(members, _batches(clouds, batch_size), passes, stochastic, seed,
                              torch.device(device), keys)
    return _stack(per_member)


def embed_one_by_one(
    members: Sequence[nn.Module],
    clouds: torch.Tensor,
    *,
    passes: int = 1,
    stochastic: bool = False,
    seed: int = 0,
    batch_size: int = 16,
    device: str | torch.device = "cpu",
) -> Embeddings:
    """The reference path: each member alone through its plain `forward` (nothing shared)."""
    keys = member_keys_of(members) if stochastic else [0] * len(members)
    per_member = []
    for m, key in zip(members, keys):
        per_member += _run_batches([_NoPrepare(m)], _batches(clouds, batch_size), passes,
                                   stochastic, seed, torch.device(device), [key])
    return _stack(per_member)


class _NoPrepare(nn.Module):
    """Hides `prepare` so a member runs its own full forward (for the reference path)."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, clouds: torch.Tensor) -> Any:
        return self.net(clouds)


# --------------------------------------------------------------------------- sets, with a cache
def _cache_file(cache_dir: Path, member_fp: str, set_fp: str, stochastic: bool, passes: int,
                seed: int, batch_size: int) -> Path:
    """Keyed by the weights, the clouds, the passes and the code that computes descriptors
    (a change to a network's forward pass must not reuse descriptors of the old one)."""
    from ualpr.provenance import code_hash

    suffix = f"-mc{passes}-seed{seed}-bs{batch_size}" if stochastic else ""
    return cache_dir / member_fp[:24] / f"{set_fp[:24]}-code{code_hash()}{suffix}.npz"


def _read_cache(path: Path, passes: int) -> tuple[list[torch.Tensor], list[Any]] | None:
    """Cached descriptors, or None when there are none or the file is not a readable cache
    (the descriptors are then computed again and the cache rewritten)."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            mean = torch.from_numpy(z["mean"])
            var = torch.from_numpy(z["variance"]) if "variance" in z.files else None
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error,
            MemoryError):
        return None
    if mean.dim() != 3 or (var is not None and var.shape != mean.shape):
        return None
    if mean.shape[0] != passes and mean.shape[0] != 1:
        return None
    if mean.shape[0] == 1 and passes > 1:
        return [mean[0]] * passes, [None if var is None else var[0]] * passes
    return list(mean), [None] * len(mean) if var is None else list(var)


def _write_cache(path: Path, means: list[torch.Tensor], vars_: list[Any], stochastic: bool) -> None:
    keep = len(means) if stochastic else 1
    arrays = {"mean": torch.stack(means[:keep]).numpy()}
    if vars_[0] is not None:
        arrays["variance"] = torch.stack(vars_[:keep]).numpy()
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)


def embed_paths(
    members: Sequence[nn.Module],
    root: str | Path,
    paths: Sequence[str],
    *,
    passes: int = 1,
    stochastic: bool = False,
    seed: int = 0,
    batch_size: int = 16,
    device: str | torch.device = "cpu",
    cache_dir: str | Path | None = None,
    desc: str | None = None,
) -> Embeddings:
    """Embeddings of the submaps `paths` under `root`; members found in the cache are not run.
    With `desc`, a progress bar of that name counts the batches."""
    from ualpr.data.clouds import load_cloud

    fps = [module_fingerprint(m) for m in members]
    set_fp = paths_fingerprint(root, paths)
    cached: list[Any] = [None] * len(members)
    files: list[Path | None] = [None] * len(members)
    if cache_dir is not None:
        for i, fp in enumerate(fps):
            files[i] = _cache_file(Path(cache_dir), fp, set_fp, stochastic, passes, seed,
                                   batch_size)
            cached[i] = _read_cache(files[i], passes)
    todo = [i for i in range(len(members)) if cached[i] is None]
    if todo:
        def batches() -> Iterator[torch.Tensor]:
            for s in range(0, len(paths), batch_size):
                chunk = [load_cloud(root, p) for p in paths[s:s + batch_size]]
                yield torch.from_numpy(np.stack(chunk))

        keys = [int(fps[i][:12], 16) for i in todo]
        stream: Any = batches()
        if desc is not None:
            from tqdm import tqdm

            stream = tqdm(stream, total=-(-len(paths) // batch_size), leave=False,
                          desc=f"{desc} ({len(todo)} network{'s' * (len(todo) > 1)})")
        fresh = _run_batches([members[i] for i in todo], stream, passes, stochastic, seed,
                             torch.device(device), keys)
        for i, result in zip(todo, fresh):
            cached[i] = result
            if files[i] is not None:
                _write_cache(files[i], result[0], result[1], stochastic)
    return _stack(cached)
