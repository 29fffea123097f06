"""`ualpr benchmark`: worlds → training → evaluation of every method → the paper's report.

Every stage is a step of a `StepStore`, keyed by its inputs, so re-running skips finished work
and a killed run resumes where it stopped. Methods are reached only through what their class
declares (`train_runs`, `from_runs`, `match`, `teacher_method`, `role`, `baseline_subrun`,
`member_subset`): the method with role "baseline" is what the tables are relative to and is
trained first; its network (seed s) is also the teacher of PPE and STUN and, where a method
declares it, a sub-run of another method (the ensemble's member 0), so it is trained once.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from ualpr.benchmark.config import BenchmarkConfig, method_sections
from ualpr.benchmark.steps import StepStore, file_digest
from ualpr.configfile import read_yaml
from ualpr.data.sets import CrossRunSet, InSessionSet
from ualpr.errors import ConfigError
from ualpr.fileio import check_output_dir, remove_stale_temps, write_text_atomic

CONFIG_NAME = "benchmark_config.yaml"  # the resolved configuration, beside the results


@dataclass
class MethodRuns:
    method: str
    runs: list[Path]


class BenchmarkRunner:
    def __init__(self, cfg: BenchmarkConfig, out: str | Path,
                 log: Callable[[str], None] = print, progress: bool = True,
                 overwrite: bool = False) -> None:
        from ualpr.methods import method_with_role

        baseline = method_with_role(list(cfg.methods), "baseline")
        if baseline is None:
            raise ConfigError("methods: the benchmark needs a baseline method (role 'baseline', "
                              "e.g. standard), the method every table is relative to")
        self.baseline: str = baseline
        self.reference: str | None = method_with_role(list(cfg.methods), "reference")
        training_order(list(cfg.methods), baseline)  # a missing teacher fails before any work
        from ualpr.devices import resolve_device

        # where evaluation and the run-time table run; a missing GPU fails before any work
        self.device = resolve_device(cfg.device)
        self.cfg = cfg
        self.out = Path(out)
        self.log = log
        self.progress = progress
        self.overwrite = overwrite
        steps = self.planned_steps()
        plan: dict[str, float] = {}
        for kind, weight in steps:
            plan[kind] = plan.get(kind, 0.0) + weight
        self.steps = StepStore(self.out, total=len(steps), plan=plan)
        self.started = time.time()
        self._verified: dict[str, Any] = {}  # per test set: its submaps' verification

    def train_weight(self, name: str, network: str | None = None) -> float:
        """A training step's units of work: network-epochs (`Method.train_cost`)."""
        from ualpr.methods import method_class
        from ualpr.training import load_config

        epochs = load_config(self.cfg.path(network or self.cfg.network)).train.epochs
        return method_class(name).train_cost(method_sections(self.cfg, name)[1], epochs)

    def eval_weight(self, name: str, size: int | None = None) -> float:
        """An evaluation step's units of work: the networks it runs per query (`size`: an
        ablation's members)."""
        from ualpr.methods import method_class

        return float(size or method_class(name).size(*method_sections(self.cfg, name)))

    def planned_steps(self) -> list[tuple[str, float]]:
        """(kind, units of work) of every step `run` passes through, done or not, in order:
        for "step k of N" and the estimate of the time left (`StepStore`)."""
        cfg = self.cfg
        steps = [("generate", 1.0)] if cfg.data.worlds is not None else []
        sizes: list[int] = []
        if self.reference is not None and cfg.ablation.ensemble_sizes:
            from ualpr.methods import method_class

            size = method_class(self.reference).size(*method_sections(cfg, self.reference))
            sizes = [m for m in cfg.ablation.ensemble_sizes if m <= size]
        for _ in cfg.train_on:
            for name in cfg.methods:
                steps += [("train", self.train_weight(name)), ("eval", self.eval_weight(name))]
            verified = cfg.verify.methods if cfg.verify is not None else []
            # a verified evaluation registers ~16 pairs a query: about three networks' work
            steps += [("eval", 3.0 * self.eval_weight(name)) for name in verified]
            steps += [("eval", self.eval_weight(str(self.reference), m)) for m in sizes]
        if cfg.architectures is not None:
            trained = [self.baseline, *([self.reference] if self.reference else [])]
            for _ in cfg.architectures.train_on or cfg.train_on:
                for network in cfg.architectures.networks.values():
                    for name in trained:
                        steps += [("train", self.train_weight(name, network)),
                                  ("eval", self.eval_weight(name))]
        if cfg.deploy is not None:
            steps.append(("train", self.train_weight(self.baseline, cfg.deploy.network)))
        return steps + ([("runtime", 1.0)] if cfg.runtime.enabled else [])

    # ------------------------------------------------------------------ data
    @property
    def data_dir(self) -> Path:
        if self.cfg.data.root is not None:
            return self.cfg.path(self.cfg.data.root)
        return self.out / "data"

    def planned_sets(self) -> tuple[set[str], set[str]] | None:
        """(evaluation sets, training sets) the worlds config will produce, without generating."""
        if self.cfg.data.worlds is None:
            return None
        from ualpr.data.synthetic.config import load_config
        from ualpr.data.synthetic.plan import plan_environment

        worlds = load_config(self.cfg.path(self.cfg.data.worlds))
        evaluation, training = set(), set()
        for spec in worlds.environments:
            if spec.cross_run is not None:
                evaluation.add(spec.name)
                training.add(spec.name)
            if spec.insession is not None:
                plan = plan_environment(worlds, spec)
                evaluation.update(r.folder for r in plan.test_sequences)
                if plan.train_sequences:
                    training.add(f"{spec.name}_insession")
        training.update(worlds.training_mixes)
        return evaluation, training

    def extra_sets(self) -> dict[str, Path]:
        """The evaluation sets of `data.extra`'s folders: {name: folder} (the first folder
        holding a name wins). A folder that holds no set, or is the data root itself, is a
        mistake (a typo, a folder not prepared yet) and refused."""
        found: dict[str, Path] = {}
        for k, extra in enumerate(self.cfg.data.extra):
            folder = self.cfg.path(extra)
            if folder.resolve() == self.data_dir.resolve():
                raise ConfigError(f"data.extra.{k} (--extra-data): {folder} is the data root "
                                  "itself, whose sets are tested already")
            held = sorted(folder.glob("*_evaluation_database.pickle"))
            if not held:
                raise ConfigError(f"data.extra.{k} (--extra-data): {folder} holds no "
                                  "evaluation set (*_evaluation_database.pickle; `ualpr "
                                  "prepare` writes them)")
            for p in held:
                found.setdefault(p.name.removesuffix("_evaluation_database.pickle"), folder)
        return found

    def set_folder(self, name: str) -> Path:
        """The folder of evaluation set `name`: the main data's, else an extra folder."""
        if (self.data_dir / f"{name}_evaluation_database.pickle").is_file():
            return self.data_dir
        return self.extra_sets().get(name, self.data_dir)

    def existing_sets(self) -> tuple[set[str], set[str]]:
        d = self.data_dir
        evaluation = {p.name.removesuffix("_evaluation_database.pickle")
                      for p in d.glob("*_evaluation_database.pickle")}
        training = {p.name.removeprefix("training_queries_").removesuffix(".pickle")
                    for p in d.glob("training_queries_*.pickle")}
        return evaluation, training

    def check_sets(self) -> None:
        """Unknown training or test sets are an error before any work starts."""
        planned = self.planned_sets()
        evaluation, training = planned if planned is not None else self.existing_sets()
        if planned is None and not evaluation | training:
            raise ConfigError(f"data.root (--data-root): {self.data_dir} is not a benchmark "
                              "folder (no training_queries_*.pickle, no "
                              "*_evaluation_database.pickle): name the folder `ualpr generate` "
                              "or `ualpr prepare` wrote")
        evaluation = evaluation | set(self.extra_sets())
        arch = self.cfg.architectures
        deploy = [self.cfg.deploy.train_on] if self.cfg.deploy is not None else []
        for name in self.cfg.train_on + (arch.train_on if arch else []) + deploy:
            if name not in training:
                key = "deploy.train_on" if name in deploy else "train_on"
                raise ConfigError(f"{key}: unknown training set {name!r} "
                                  f"(available: {', '.join(sorted(training)) or 'none'})")
        for name in self.cfg.test_on:
            if name not in evaluation:
                hint = ("" if self.cfg.data.extra else "; sets made elsewhere, such as real "
                        "recordings `ualpr prepare` made, come from --extra-data DIR")
                raise ConfigError(f"test_on: unknown evaluation set {name!r} "
                                  f"(available: {', '.join(sorted(evaluation)) or 'none'}"
                                  f"{hint})")

    def generate(self) -> None:
        if self.cfg.data.worlds is None:
            return
        from ualpr.data.synthetic.config import load_config
        from ualpr.data.synthetic.generate import generate

        worlds_path = self.cfg.path(self.cfg.data.worlds)
        worlds = load_config(worlds_path)

        def run() -> dict:
            summary = generate(worlds, self.data_dir, workers=self.cfg.workers,
                               progress=self.progress, preview=True)
            return {"previews": [str(p) for p in summary.get("previews", [])]}

        self.steps.run("generate", {"worlds": worlds.model_dump(mode="json")}, run, self.log)

    def environment_of(self, set_name: str) -> str:
        """The environment a set belongs to: the config's map, else the longest known
        environment name the set's name starts with, else the name itself."""
        if set_name in self.cfg.environments:
            return self.cfg.environments[set_name]
        known = set(self.cfg.environments.values())
        meta = self.data_dir / "benchmark.json"
        if meta.is_file():
            known |= {e["name"] for e in json.loads(meta.read_text()).get("environments", [])}
        matches = [e for e in known if set_name == e or set_name.startswith(e + "_")]
        return max(matches, key=len) if matches else set_name

    # ------------------------------------------------------------------ training
    def _train_config(self, train_set: str, network: str, tag: str = "") -> Path:
        """A network's training config for one training set, saved beside the results."""
        from ualpr.training import load_config

        base = load_config(self.cfg.path(network))
        data = base.data.model_copy(update={"training_set": train_set})
        cfg = base.model_copy(update={"data": data, "seed": self.cfg.seed,
                                      "device": self.cfg.device})
        path = self.out / "configs" / f"train_{train_set}{tag}.yaml"
        write_text_atomic(path, cfg.to_yaml())
        return path

    def train(self, train_set: str, network: str | None = None,
              methods: list[str] | None = None, tag: str = "") -> dict[str, MethodRuns]:
        """Train what `methods` (default: the config's) need on `train_set` with `network`
        (default: the config's); `tag` keeps other networks' runs and steps apart."""
        from ualpr.methods import TrainRequest, method_class

        config = self._train_config(train_set, network or self.cfg.network, tag)
        pickle_path = self.data_dir / f"training_queries_{train_set}.pickle"
        data_key = file_digest(pickle_path)
        runs_dir = self.out / "runs" / f"{train_set}{tag}"
        result: dict[str, MethodRuns] = {}
        standard_run: Path | None = None
        for name in training_order(methods or list(self.cfg.methods), self.baseline):
            _, train_opts = method_sections(self.cfg, name)
            out = runs_dir / name
            step = f"train/{train_set}{tag}/{name}"
            cls = method_class(name)
            inputs = {"config": config.read_text(), "train": train_opts, "data": data_key,
                      "seed": self.cfg.seed, "method_code": method_code(cls)}
            teacher = None
            if name != self.baseline:
                teacher = runs_dir / cls.teacher_method
                inputs["teacher"] = self.steps.record(
                    f"train/{train_set}{tag}/{cls.teacher_method}").key
            key = self.steps.key(inputs)
            if not self.steps.is_done(step, key) and out.exists() and self.steps.record(step):
                shutil.rmtree(out)  # trained from other inputs: start again
            if standard_run is not None and cls.baseline_subrun:
                _share_run(out / cls.baseline_subrun, standard_run)
            request = TrainRequest(
                data=self.data_dir, out=out, config=config, method_train=train_opts,
                teacher=teacher, seed=self.cfg.seed, resume=True, device=self.cfg.device,
                progress=self.progress)
            holder: dict[str, list[Path]] = {}

            def run(cls=cls, request=request, holder=holder) -> dict:
                holder["runs"] = cls.train_runs(request)
                return {"runs": [str(p) for p in holder["runs"]]}

            rec = self.steps.run(step, inputs, run, self.log,
                                 weight=self.train_weight(name, network))
            runs = holder.get("runs") or [Path(p) for p in rec.info["runs"]]
            result[name] = MethodRuns(name, runs)
            if name == self.baseline:
                standard_run = runs[0]
        return result

    # ------------------------------------------------------------------ evaluation
    def load_test_sets(self) -> list[CrossRunSet | InSessionSet]:
        from ualpr.data.sets import find_evaluation_sets

        return [find_evaluation_sets(self.set_folder(name), [name])[0]
                for name in self.cfg.test_on]

    def _set_digest(self, s: CrossRunSet | InSessionSet) -> str:
        files = sorted(self.set_folder(s.name).glob(f"{s.name}_evaluation_*.pickle"))
        return file_digest(*files)

    def verified_sets(self, sets: list[CrossRunSet | InSessionSet]) -> dict:
        """Each test set's submaps to verify on, one per set for the whole run, so that the
        verified methods share the pairs they all propose."""
        from ualpr.evaluation.verified import VerifiedSet
        from ualpr.verification import Verifier

        options = self.cfg.verify_options()
        for s in sets:
            if s.name not in self._verified:
                verifier = Verifier(options, self.cfg.protocol(s.name).place_radius(s))
                self._verified[s.name] = VerifiedSet(s.root, s.paths(), verifier,
                                                     self._crop_m(s.name))
        return {s.name: self._verified[s.name] for s in sets}

    def _crop_m(self, set_name: str) -> float:
        """The crop radius a set's `.bin` submaps were cut at (their scale), from the data's
        benchmark.json, else the 25 m of Oxford and the generated worlds."""
        meta = self.set_folder(set_name) / "benchmark.json"
        if meta.is_file():
            crop = json.loads(meta.read_text()).get("config", {}).get("submap", {}).get("crop_m")
            if isinstance(crop, (int, float)) and crop > 0:
                return float(crop)
        return 25.0

    def evaluate(self, train_set: str, method: str, runs: list[Path],
                 sets: list[CrossRunSet | InSessionSet], label: str | None = None,
                 train_key: str = "", verify: bool = False) -> dict[str, dict]:
        """Evaluate one method (its runs) on every test set; returns {set: metrics}.
        Results go to `results/<train_set>/<label>/<set>/`; `verify`: its candidates verified
        geometrically (the config's `verify:`), as `<method>+verify`."""
        from ualpr.methods import method_class
        from ualpr.methods.evaluate import evaluate_method_on_sets

        label = label or (f"{method}+verify" if verify else method)
        options, _ = method_sections(self.cfg, method)
        out = self.out / "results" / train_set / label
        inputs = {"train": train_key, "runs": [str(r) for r in runs], "options": options,
                  "sets": {s.name: self._set_digest(s) for s in sets},
                  "radii": {s.name: self.cfg.protocol(s.name).place_radius(s) for s in sets},
                  **({"protocols": {s.name: self.cfg.protocols[s.name].model_dump()
                                    for s in sets if s.name in self.cfg.protocols}}
                     if self.cfg.protocols else {}),
                  "intervals": self.cfg.intervals.model_dump(),
                  "method_code": method_code(method_class(method))}
        if verify:
            inputs["verify"] = {"options": self.cfg.verify_options().model_dump(),
                                "k": self.cfg.verify.k}

        def run() -> dict:
            m = method_class(method).from_runs(runs, options, device=self.device)
            evaluate_method_on_sets(m, sets, out, cache_dir=self.out / "cache",
                                    bootstraps={s.name: self.cfg.bootstrap(s.name)
                                                for s in sets},
                                    progress=self.progress,
                                    protocols={s.name: self.cfg.protocol(s.name) for s in sets},
                                    verified=self.verified_sets(sets) if verify else None,
                                    verify_k=self.cfg.verify.k if verify else 10)
            return {}

        weight = self.eval_weight(method, len(runs) if label != method else None)
        self.steps.run(f"eval/{train_set}/{label}", inputs, run, self.log, weight=weight)
        return {s.name: json.loads((out / s.name / "metrics.json").read_text()) for s in sets}

    def runtime(self) -> list[dict]:
        if not self.cfg.runtime.enabled:
            return []
        from ualpr.methods.runtime import measure_runtime
        from ualpr.training import load_config

        net = load_config(self.cfg.path(self.cfg.network)).model
        from ualpr.methods import method_class

        rows = []
        for name in self.cfg.methods:
            options, train = method_sections(self.cfg, name)
            cls = method_class(name)
            size = cls.size(options, train)
            row = (name if size == 1 else f"{name}{size}", name, size)
            overrides = cls.network_overrides(train)
            rows.append((*row, overrides) if overrides else row)
        path = self.out / "runtime.json"
        inputs = {"rows": rows, "model": net.model_dump(mode="json"), "format": 3,
                  "runtime": self.cfg.runtime.model_dump(), "device": str(self.device)}

        def run() -> dict:
            measured = measure_runtime(rows, model=net.name, model_kwargs=net.kwargs,
                                       database_size=self.cfg.runtime.database,
                                       queries=self.cfg.runtime.queries,
                                       rounds=self.cfg.runtime.rounds, device=self.device,
                                       progress=self.progress)
            table = [{"method": r.label, "name": r.method, "queries_per_s": r.queries_per_second,
                      "ms_per_query": r.ms_per_query, "ms_per_query_p25": r.ms_per_query_p25,
                      "ms_per_query_p75": r.ms_per_query_p75, "ms_embed": r.ms_embed,
                      "ms_match": r.ms_match, "device": r.device} for r in measured]
            table += self._verified_runtime(table)
            write_text_atomic(path, json.dumps(table, indent=2) + "\n")
            return {}

        if self.cfg.verify is not None:
            inputs["verify"] = {"methods": self.cfg.verify.methods, "k": self.cfg.verify.k,
                                "options": self.cfg.verify_options().model_dump()}
        self.steps.run("runtime", inputs, run, self.log)
        return json.loads(path.read_text())

    def _verified_runtime(self, table: list[dict]) -> list[dict]:
        """Table III's rows of the verified methods: the method's time plus one query's
        verification on the first test set's submaps (`verification_ms`, the top-k and the
        neighbours of the first few)."""
        if self.cfg.verify is None:
            return []
        from ualpr.evaluation.verified import verification_ms

        first = self.load_test_sets()[0]
        checked = self.verified_sets([first])[first.name]
        o = checked.verifier.options
        ms = verification_ms(checked, self.cfg.runtime.queries,
                             self.cfg.verify.k + o.neighbours_of_top * 2 * o.neighbour_span)
        rows = []
        for name in self.cfg.verify.methods:
            base = next(r for r in table if r["name"] == name)
            kept = {k: v for k, v in base.items()  # one median, not a spread of its own
                    if k not in ("ms_per_query_p25", "ms_per_query_p75")}
            rows.append({**kept, "method": f"{base['method']}+verify",
                         "name": f"{name}+verify", "ms_per_query": base["ms_per_query"] + ms,
                         "ms_match": base["ms_match"] + ms,
                         "queries_per_s": 1000.0 / (base["ms_per_query"] + ms)})
        return rows

    # ------------------------------------------------------------------ everything
    def preflight(self) -> None:
        """Every check that needs no work, before the output folder is touched: its place, the
        run it may hold (`check_same_benchmark`), the sets the config names."""
        check_output_dir(self.out)
        check_same_benchmark(self.out, self.cfg, self.overwrite)
        self.check_sets()

    def run(self) -> Path:
        from ualpr.benchmark.report import build_report
        from ualpr.reproducibility import prepare_cpu_math

        prepare_cpu_math()
        self.preflight()
        remove_stale_temps(self.out)  # what a killed run was writing when it died
        self.out.mkdir(parents=True, exist_ok=True)
        write_text_atomic(self.out / CONFIG_NAME, config_text(self.cfg))
        self.generate()
        self.check_sets()
        sets = self.load_test_sets()
        results: dict[str, dict[str, dict[str, dict]]] = {}
        ablation: dict[str, dict[int, dict[str, dict]]] = {}
        for train_set in self.cfg.train_on:
            trained = self.train(train_set)
            results[train_set] = {}
            verified = self.cfg.verify.methods if self.cfg.verify is not None else []
            for name, mr in trained.items():
                key = self.steps.record(f"train/{train_set}/{name}").key
                results[train_set][name] = self.evaluate(train_set, name, mr.runs, sets,
                                                         train_key=key)
            for name in verified:  # after every unverified row: their order in the tables
                key = self.steps.record(f"train/{train_set}/{name}").key
                results[train_set][f"{name}+verify"] = self.evaluate(
                    train_set, name, trained[name].runs, sets, train_key=key, verify=True)
            reference = self.reference
            if self.cfg.ablation.ensemble_sizes and reference in trained:
                from ualpr.methods import method_class

                cls = method_class(reference)
                runs = trained[reference].runs
                key = self.steps.record(f"train/{train_set}/{reference}").key
                ablation[train_set] = {
                    m: self.evaluate(train_set, reference, cls.member_subset(runs, m), sets,
                                     label=f"{reference}_M{m}", train_key=key)
                    for m in self.cfg.ablation.ensemble_sizes
                    if m <= cls.size(*method_sections(self.cfg, reference))
                }
        architectures = self.architectures(sets)
        self.deploy()
        runtime = self.runtime()
        return build_report(self, sets, results, ablation, runtime, architectures)

    def deploy(self) -> Path | None:
        """The config's network for loop closure on raw scans (`deploy:`), trained beside the
        benchmark's: OUT/runs/<train_on>@deploy/standard."""
        section = self.cfg.deploy
        if section is None:
            return None
        trained = self.train(section.train_on, section.network, [self.baseline], "@deploy")
        return trained[self.baseline].runs[0]

    def architectures(self, sets: list[CrossRunSet | InSessionSet]) -> dict:
        """The paper's Figure 4: Standard and Ensembles for each network of the config's
        `architectures` section; {train_set: {network: {method: {set: metrics}}}}."""
        section = self.cfg.architectures
        out: dict[str, dict[str, dict[str, dict]]] = {}
        if section is None:
            return out
        for train_set in section.train_on or self.cfg.train_on:
            out[train_set] = {}
            for network, config in section.networks.items():
                tag = f"@{network}"
                trained = self.train(train_set, config,
                                     [self.baseline, *([self.reference] if self.reference else [])],
                                     tag)
                out[train_set][network] = {
                    name: self.evaluate(f"{train_set}{tag}", name, mr.runs, sets,
                                        train_key=self.steps.record(
                                            f"train/{train_set}{tag}/{name}").key)
                    for name, mr in trained.items()
                }
        return out


def training_order(methods: list[str], baseline: str) -> list[str]:
    """The baseline first, then every method after the method it learns from (its
    `teacher_method`), otherwise in the given order. A teacher missing from `methods` is an
    error that names it."""
    from ualpr.methods import method_class

    todo = [baseline] + [m for m in methods if m != baseline]
    for name in todo[1:]:
        teacher = method_class(name).teacher_method
        if teacher not in todo:
            raise ConfigError(f"methods: {name!r} learns from {teacher!r}, which is not among "
                              f"the benchmark's methods; add `{teacher}: {{}}`")
    order: list[str] = [baseline]
    while len(order) < len(todo):
        ready = [m for m in todo if m not in order
                 and method_class(m).teacher_method in order]
        if not ready:
            raise ConfigError(f"methods: circular teachers among {', '.join(todo)}")
        order.append(ready[0])
    return order


def method_code(cls: type) -> str:
    """A hash of the file that defines a method outside ualpr (a method of one's own), so that
    editing it redoes its steps as a change to ualpr's code does; '' for ualpr's own (the code
    hash of every step covers them)."""
    import inspect

    path = Path(inspect.getfile(cls)).resolve()
    if path.is_relative_to(Path(__file__).resolve().parents[1]):
        return ""
    return file_digest(path)


def _share_run(link: Path, standard_run: Path) -> None:
    """A method whose sub-run is the Standard network (same config and seed) links to it."""
    if link.exists() or link.is_symlink():
        return
    link.parent.mkdir(parents=True, exist_ok=True)
    os.symlink(os.path.relpath(standard_run, link.parent), link)


def resolve_config(config_path: str | Path, overrides: Sequence[tuple[str, Any]] = (),
                   seed: int | None = None, device: str | None = None) -> BenchmarkConfig:
    """The configuration a run uses: the file, `overrides` (`(dotted.key, value)`, as `--set`)
    applied before validation, then `seed` and `device` (auto, cpu, cuda or cuda:N)."""
    from ualpr.benchmark.config import load_benchmark_config
    from ualpr.devices import check_device

    cfg = load_benchmark_config(config_path, overrides)
    if seed is not None:
        cfg = cfg.model_copy(update={"seed": seed})
    if device is not None:
        cfg = cfg.model_copy(update={"device": check_device(device)})
    return cfg


def config_text(cfg: BenchmarkConfig) -> str:
    """The resolved configuration as OUT/benchmark_config.yaml (and --print-config) shows it."""
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)


def _flat(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, dict) and value:
        return {k: v for key, item in value.items()
                for k, v in _flat(item, f"{prefix}{key}.").items()}
    return {prefix.removesuffix("."): value}


def differing_keys(saved: Any, cfg: BenchmarkConfig) -> list[str]:
    """The dotted keys in which a saved configuration differs from `cfg`, `device` aside (where
    a run computes does not change what it computes). The saved one is completed with the
    defaults of keys it does not name, so a run of an earlier ualpr resumes."""
    if isinstance(saved, dict):
        with contextlib.suppress(ValueError):  # else compared as written: every key differs
            saved = type(cfg).model_validate(saved).model_dump(mode="json")
    old, new = _flat(saved if isinstance(saved, dict) else {}), _flat(cfg.model_dump(mode="json"))
    return sorted(k for k in set(old) | set(new)
                  if k != "device" and old.get(k, ...) != new.get(k, ...))


def check_same_benchmark(out: str | Path, cfg: BenchmarkConfig, overwrite: bool = False) -> None:
    """Refuse an output folder that holds the run of another configuration: its steps would mix
    with this one's and its saved config would be replaced. Another seed is always refused (one
    folder per seed is what `ualpr combine` reads); `overwrite` lets another configuration reuse
    the folder, its steps redone where their inputs changed."""
    saved = Path(out) / CONFIG_NAME
    if not saved.is_file():
        return
    old = read_yaml(saved, "saved benchmark config")
    keys = differing_keys(old, cfg)
    if "seed" in keys:
        seed = old.get("seed") if isinstance(old, dict) else None
        raise ConfigError(f"--out {out}: holds the run of seed {seed}, not {cfg.seed}; give "
                          "each seed its own folder (`ualpr combine` averages them)")
    if keys and not overwrite:
        shown = ", ".join(keys[:6]) + (f" and {len(keys) - 6} more" if len(keys) > 6 else "")
        raise ConfigError(f"--out {out}: holds the run of another configuration ({saved} "
                          f"differs in {shown}); give this one a new folder, or --overwrite to "
                          "redo the steps whose inputs changed")


def run_benchmark(config_path: str | Path, out: str | Path, progress: bool = True,
                  log: Callable[[str], None] = print, seed: int | None = None,
                  device: str | None = None,
                  overrides: Sequence[tuple[str, Any]] = (), overwrite: bool = False) -> Path:
    """Run the benchmark of `config_path` (as `resolve_config` resolves it) into `out`, which
    must not hold another configuration's run unless `overwrite` (`check_same_benchmark`).
    OUT/benchmark_config.yaml holds the configuration."""
    cfg = resolve_config(config_path, overrides, seed, device)
    check_output_dir(out)
    return BenchmarkRunner(cfg, out, log=log, progress=progress, overwrite=overwrite).run()

