"""PPE (Probabilistic Place Embeddings, after PFE): a Gaussian per descriptor, ranked by MLS.

A variance head on the pooled descriptor of a FROZEN standard network: Linear-BN-ReLU-Linear
gives v, and the variance is 1e-6 + exp(a v + b) with learnable scalars a, b (initialised 1e-4,
-7), so training starts from a small, almost constant variance. The released code applied the
head per voxel and swapped BatchNorm's eps and momentum; here it acts on the descriptor and
BatchNorm keeps PyTorch's meaning of both. The head is trained with the mean negative Mutual
Likelihood Score over the positive pairs of each batch (Adam, lr 0.01 as released); database
entries are ranked by MLS and U = -MLS of the match:

    MLS(q, n) = -1/2 sum_l [ (mu_q - mu_n)^2 / (s_q + s_n) + log(s_q + s_n) ] - L/2 log(2 pi)

(s = variance; the paper prints (mu_q + mu_n)^2, a typo). Because the backbone is frozen and
the head sees only the descriptor, the head trains on descriptors computed once (cached), which
makes training a matter of seconds; `mu` is the L2-normalised descriptor (as in PFE), the same
direction cosine ranking uses.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from scipy import sparse
from torch import nn

from ualpr.embeddings import Embeddings, Matches
from ualpr.errors import ConfigError, UalprError
from ualpr.evaluation.retrieval import member_similarities
from ualpr.methods.base import Method, NetworkFactory, TrainRequest, parse_options
from ualpr.methods.embedding import module_fingerprint
from ualpr.methods.heads import OnDescriptor, descriptor_dim
from ualpr.methods.runs import (
    find_training_set,
    linked_run,
    load_network,
    load_run_weights,
    read_method_json,
    refuse_to_overwrite,
    single_run,
    train_method_run,
)
from ualpr.training.distributed import DistContext, gather, gather_with_grad
from ualpr.training.loop import Objective, Schedule

LOG_2PI = math.log(2 * math.pi)


# --------------------------------------------------------------------------- the network
class PPEHead(nn.Module):
    """Variance (B, L) of a descriptor (B, L): 1e-6 + exp(a * MLP(d) + b)."""

    def __init__(self, dim: int = 256, hidden: int = 256) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(dim, hidden), nn.BatchNorm1d(hidden), nn.ReLU(inplace=True),
            nn.Linear(hidden, dim),
        )
        self.scale = nn.Parameter(torch.tensor(1e-4))
        self.shift = nn.Parameter(torch.tensor(-7.0))

    def forward(self, descriptor: torch.Tensor) -> torch.Tensor:
        return 1e-6 + torch.exp(self.scale * self.mlp(descriptor) + self.shift)


def gaussian(d: torch.Tensor, head: nn.Module,
             normalize: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """(mu, variance) of descriptors: `mu` the descriptor (unit length with `normalize`), the
    variance `head`'s (the head being trained, or its DDP wrapper)."""
    mu = F.normalize(d, dim=-1) if normalize else d
    return mu, head(d)


class PPENetwork(OnDescriptor):
    """Frozen network + variance head: `forward(clouds) -> (mu, variance)`."""

    def __init__(self, net: nn.Module, head: PPEHead, normalize: bool = True) -> None:
        super().__init__(net)
        self.head = head
        self.normalize = normalize
        for p in self.net.parameters():
            p.requires_grad_(False)

    def train(self, mode: bool = True) -> PPENetwork:
        super().train(mode)
        self.net.eval()  # frozen: its batch norm statistics never move
        return self

    def from_descriptor(self, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return gaussian(d, self.head, self.normalize)


# --------------------------------------------------------------------------- MLS
def mls_pairs(mu_a: torch.Tensor, var_a: torch.Tensor, mu_b: torch.Tensor,
              var_b: torch.Tensor) -> torch.Tensor:
    """MLS of matching rows: (..., L) x (..., L) -> (...)."""
    s = var_a + var_b
    length = mu_a.shape[-1]
    return -0.5 * (((mu_a - mu_b) ** 2 / s) + torch.log(s)).sum(-1) - 0.5 * length * LOG_2PI


def mls_topk(
    query_mu: torch.Tensor, query_var: torch.Tensor, db_mu: torch.Tensor, db_var: torch.Tensor,
    k: int, max_elements: int = 1 << 22,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The k database entries of highest MLS per query: (indices, scores) (Nq, k'), best first.

    MLS does not factor into a matrix product (the variances couple every pair), so the score
    block needs (queries x entries x L) work; it is computed in blocks of at most
    `max_elements` values, keeping a running top-k, so memory stays bounded for any set size.
    """
    nq, length = query_mu.shape
    nd = db_mu.shape[0]
    if nd == 0:
        raise ValueError("the database is empty")
    k = min(k, nd)
    cd = max(1, min(nd, max_elements // max(length, 1)))
    cq = max(1, min(nq, max_elements // (cd * length)))
    out_idx, out_val = [], []
    for qs in range(0, nq, cq):
        qm, qv = query_mu[qs:qs + cq, None, :], query_var[qs:qs + cq, None, :]
        best_val = torch.full((qm.shape[0], 0), -math.inf, dtype=query_mu.dtype,
                              device=query_mu.device)
        best_idx = torch.zeros((qm.shape[0], 0), dtype=torch.long, device=query_mu.device)
        for ds in range(0, nd, cd):
            block = mls_pairs(qm, qv, db_mu[None, ds:ds + cd], db_var[None, ds:ds + cd])
            idx = torch.arange(ds, ds + block.shape[1], device=block.device).expand_as(block)
            vals = torch.cat([best_val, block], 1)
            ids = torch.cat([best_idx, idx], 1)
            top = torch.topk(vals, min(k, vals.shape[1]), dim=1)
            best_val, best_idx = top.values, ids.gather(1, top.indices)
        out_idx.append(best_idx)
        out_val.append(best_val)
    if not out_idx:
        return torch.zeros(0, k, dtype=torch.long), torch.zeros(0, k)
    return torch.cat(out_idx), torch.cat(out_val)


def mls_loss(mu: torch.Tensor, var: torch.Tensor, positive_mask: torch.Tensor) -> torch.Tensor:
    """Mean negative MLS over the positive pairs (i, j), i != j, of a batch (B, L)."""
    mask = positive_mask.bool().clone()
    mask.fill_diagonal_(False)
    i, j = mask.nonzero(as_tuple=True)
    if len(i) == 0:
        return mu.sum() * 0.0
    # index_select, not fancy indexing: the backward of `mu[i]` with repeated indices is an
    # accumulating index_put that sums in a thread-dependent order on CPU (PPE training was
    # not reproducible with two threads); index_select's backward is a deterministic index_add
    pick = torch.index_select
    return -mls_pairs(pick(mu, 0, i), pick(var, 0, i), pick(mu, 0, j), pick(var, 0, j)).mean()


class MLSLoss(nn.Module):
    """`mls_loss` as a loss module: `(mu, var, positive_mask) -> (loss, stats)`."""

    def forward(self, mu: torch.Tensor, var: torch.Tensor,
                positive_mask: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        loss = mls_loss(mu, var, positive_mask)
        return loss, {"loss": float(loss.detach()), "variance": float(var.detach().mean())}


# --------------------------------------------------------------------------- the method
@dataclass
class PPEOptions:
    batch_size: int = 16
    max_elements: int = 1 << 22

    def __post_init__(self) -> None:
        if self.batch_size < 1 or self.max_elements < 1:
            raise ValueError("batch_size and max_elements must be >= 1")


@dataclass
class PPETrainOptions:
    lr: float = 0.01           # the released code's
    epochs: int = 40
    batch_pairs: int = 64      # a batch is this many (anchor, positive) pairs
    hidden: int = 256
    normalize: bool = True
    weight_decay: float = 0.0

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_pairs < 1 or self.hidden < 1 or not self.lr > 0:
            raise ValueError("epochs, batch_pairs and hidden must be >= 1 and lr > 0")


class PPE(Method):
    """MLS ranking over Gaussian embeddings from a frozen network and a variance head."""

    name = "ppe"
    title = "PPE"
    paper = True
    block_safe = True  # U reads the query and its top-1 alone
    Options = PPEOptions
    TrainOptions = PPETrainOptions
    descriptor_arrays = ("variance",)
    ranks_by_cosine = False  # by mutual likelihood score

    def __init__(self, members: Sequence[nn.Module], *, max_elements: int = 1 << 22,
                 **kwargs: Any) -> None:
        super().__init__(members, **kwargs)
        self.max_elements = max_elements

    def match(self, query: Embeddings, database: Embeddings, k: int) -> Matches:
        if query.variance is None or database.variance is None:
            raise ValueError("PPE matching needs embeddings with a variance")
        if query.num_members != 1 or database.num_members != 1:
            raise ValueError("PPE matches single-member embeddings")
        indices, scores = mls_topk(query.mean[0], query.variance[0], database.mean[0],
                                   database.variance[0], k, self.max_elements)
        sim = member_similarities(query.mean, database.mean, indices[:, 0]).mean(0)
        return Matches(indices=indices, scores=scores, uncertainty=-scores[:, 0],
                       similarity_uncertainty=-sim)

    @classmethod
    def from_runs(
        cls, runs: Sequence[Path], options: Mapping[str, Any] | None = None,
        device: str | torch.device = "cpu",
    ) -> PPE:
        opts = parse_options(PPEOptions, options, f"method {cls.name!r} options")
        run = single_run(cls.name, runs)
        net = load_ppe_network(run)
        return cls([net], batch_size=opts.batch_size, max_elements=opts.max_elements,
                   device=device)

    @classmethod
    def from_descriptors(cls, options: Mapping[str, Any] | None = None) -> PPE:
        """MLS between the file's Gaussian embeddings (descriptor = mean, variance)."""
        opts = parse_options(PPEOptions, options, f"method {cls.name!r} options")
        return cls([], max_elements=opts.max_elements, matching_only=True)

    @classmethod
    def untrained(cls, make_network: NetworkFactory, size: int = 1) -> PPE:
        net = make_network(0)
        return cls([PPENetwork(net, PPEHead(descriptor_dim(net))).eval()])

    @classmethod
    def train_runs(cls, request: TrainRequest) -> list[Path]:
        opts = parse_options(PPETrainOptions, request.method_train, f"method {cls.name!r} train")
        if request.teacher is None:
            raise ConfigError("PPE trains a head on a frozen standard network: pass --teacher RUN")
        train_ppe(request, opts)
        return [request.out]


def load_ppe_network(run: Path) -> PPENetwork:
    record = read_method_json(run, "ppe", {"teacher": str, "teacher_fingerprint": str,
                                           "dim": int, "hidden": int, "normalize": bool})
    if not record.get("complete", True):  # runs of an earlier ualpr have no such key
        raise UalprError(f"{run}: PPE training has not finished; re-run it with --resume")
    backbone = load_network(linked_run(run, record["teacher"]))
    if module_fingerprint(backbone) != record["teacher_fingerprint"]:
        raise UalprError(f"{run}: its teacher run {record['teacher']} has changed since the head "
                         "was trained; retrain the head")
    head = load_run_weights(run, PPEHead(record["dim"], record["hidden"]), "PPE head weights",
                            "head.safetensors")
    return PPENetwork(backbone, head, record["normalize"]).eval()


# --------------------------------------------------------------------------- training
def positive_pair_batches(
    positives: Sequence[np.ndarray], batch_pairs: int, rng: np.random.Generator,
) -> list[np.ndarray]:
    """One epoch of batches, each the indices of `batch_pairs` (anchor, random positive) pairs.

    Every element with a positive is an anchor once per epoch, in random order, which is how
    the base network's sampler builds batches from pairs of positives.
    """
    anchors = np.array([i for i, p in enumerate(positives) if len(p)], np.int64)
    rng.shuffle(anchors)
    batches = []
    for s in range(0, len(anchors), batch_pairs):
        a = anchors[s:s + batch_pairs]
        pos = np.array([rng.choice(positives[i]) for i in a], np.int64)
        batches.append(np.stack([a, pos], 1).reshape(-1))
    return batches


def positive_matrix(positives: Sequence[np.ndarray]) -> sparse.csr_matrix:
    """The geographic positives as a sparse (N, N) boolean matrix, for fast batch masks."""
    rows = np.repeat(np.arange(len(positives)), [len(p) for p in positives])
    cols = np.concatenate([np.asarray(p, np.int64) for p in positives]) if positives else []
    n = len(positives)
    return sparse.csr_matrix((np.ones(len(rows), bool), (rows, cols)), shape=(n, n))


def positive_mask(batch: np.ndarray, positives: sparse.csr_matrix) -> torch.Tensor:
    """(B, B) geographic positives among the batch's elements (a repeated element is positive)."""
    mask = positives[batch][:, batch].toarray().astype(bool)
    mask |= batch[:, None] == batch[None, :]
    return torch.from_numpy(mask)


class PPEObjective(Objective):
    """The variance head (the trained module, a `PPEHead`) learns the mutual likelihood score
    of positive pairs, on descriptors of the training clouds from the frozen network (computed
    once, through the cache); every positive pair of the global batch counts, wherever its two
    halves were computed."""

    def __init__(self, descriptors: torch.Tensor, positives: Sequence[np.ndarray],
                 batch_pairs: int, seed: int, ctx: DistContext, normalize: bool = True) -> None:
        super().__init__(ctx)
        self.descriptors, self.normalize = descriptors, normalize
        self.positives, self.batch_pairs, self.seed = positives, batch_pairs, seed
        self.pos_matrix = positive_matrix(positives)
        self.loss_fn = MLSLoss()

    def batches(self, epoch: int) -> list[np.ndarray]:
        rng = np.random.default_rng([self.seed, epoch - 1])
        return positive_pair_batches(self.positives, self.batch_pairs, rng)

    def loss(self, module: nn.Module, batch: np.ndarray, epoch: int,
             step: int) -> tuple[torch.Tensor, dict[str, float]]:
        from ualpr.training.loop import share

        # a batch is (anchor, positive) pairs side by side: each process takes whole pairs
        mine = share(batch.reshape(-1, 2), self.ctx).reshape(-1)
        d = self.descriptors[torch.from_numpy(mine).to(self.ctx.device)]
        mu, var = gaussian(d, module, self.normalize)
        mask = positive_mask(batch, self.pos_matrix).to(self.ctx.device)
        return self.loss_fn(gather(mu, self.ctx), gather_with_grad(var, self.ctx), mask)


def train_ppe(request: TrainRequest, opts: PPETrainOptions) -> None:
    """Train the variance head on descriptors of the training set from the frozen teacher,
    through the one training loop (resumable per epoch)."""
    from ualpr.training.distributed import init_distributed
    from ualpr.training.trainer import check_positive_pairs

    out = Path(request.out)
    refuse_to_overwrite(out, request.resume)
    out.mkdir(parents=True, exist_ok=True)
    teacher_run = Path(request.teacher).resolve()
    ctx = init_distributed(request.device or "auto")
    backbone = load_network(teacher_run).to(ctx.device)
    training = find_training_set(request.data, teacher_run)
    check_positive_pairs(training)  # the head learns from positive pairs: refuse a set without
    order = sorted(training.tuples)
    paths = [training.tuples[i].rel_scan_filepath for i in order]
    index_of = {t: n for n, t in enumerate(order)}
    positives = [np.array([index_of[int(p)] for p in training.tuples[i].positives
                           if int(p) in index_of and int(p) != i], np.int64) for i in order]
    seed = request.seed or 0
    torch.manual_seed(seed)
    descriptors = _frozen_descriptors(backbone, training.root, paths, out / "descriptor_cache",
                                      ctx.device, request.progress).to(ctx.device)
    dim = descriptors.shape[1]
    head = PPEHead(dim, opts.hidden).to(ctx.device)
    objective = PPEObjective(descriptors, positives, opts.batch_pairs, seed, ctx,
                             opts.normalize)
    record = {"method": "ppe", "teacher": str(teacher_run),
              "teacher_fingerprint": module_fingerprint(backbone), "dim": dim,
              "hidden": opts.hidden, "normalize": opts.normalize, "train": asdict(opts),
              "seed": seed}
    train_method_run(out, head, objective, Schedule(opts.epochs, opts.lr, opts.weight_decay),
                     record, seed=seed, resume=request.resume, progress=request.progress,
                     desc="ppe epoch")


def _frozen_descriptors(backbone: nn.Module, root: Path, paths: Sequence[str], cache: Path,
                   device: torch.device, progress: bool = False) -> torch.Tensor:
    """Descriptors (N, L) of the training clouds from the frozen network, via the cache."""
    from ualpr.methods.embedding import embed_paths

    return embed_paths([backbone], root, paths, device=device, cache_dir=cache,
                       desc="ppe: the teacher embeds the training clouds" if progress else None,
                       ).mean[0]
