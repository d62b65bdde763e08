"""Seeded sweeps: every configuration on every fold and seed, two runs at a time, one thread each, under nice.

python -m export.sweep run oracle-swap-md oracle-nohead      # runs what is missing, resumes what was cut off
python -m export.sweep table                                  # mean and spread per configuration from runs.jsonl
python -m export.sweep ship px-swap-md-nohead --as vg         # best-on-dev seed per fold -> models/vg-<fold>
                                                              # (a fresh checkout: trained again, must repeat its record)
python -m export.sweep ship C --as vg --models build/cand-C   # the same into another folder, to measure it first
                                                              # (runtime robustness --models build/cand-C --split dev)
python -m export.sweep ensemble px-patch-swap-md-nohead       # the seeds deciding together (mean probabilities);
                                                              # several configurations: all their seeds together;
python -m export.sweep ensemble models/vg models/lo           # models/<prefix>: the shipped model of each fold

Each run trains into build/runs/<config>-<fold>-s<seed>/ (train.log, last.pt, best.pt, results.json); a finished
run appends one line to export/runs.jsonl (committed: the record of every run tried, winners and losers).
Configurations are decided on mean dev beam success over folds and seeds, never on test.
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from . import data

RUNS = data.ROOT / "build" / "runs"
RECORD = Path(__file__).resolve().parent / "runs.jsonl"
SEEDS = (1, 2, 3)
SHIPPED = ["--dropout", "0.3", "--word-dropout", "0.1"]

# name -> train.py arguments (after `nav`). Never edit a configuration that has runs: add a new name.
CONFIGS = {
    "lo": ["--kind", "lo", *SHIPPED],
    "oracle": ["--kind", "vg", "--features", "oracle", *SHIPPED],
    "oracle-swap-md": ["--kind", "vg", "--features", "oracle", *SHIPPED, "--swap", "1", "--modality-dropout", "0.3"],
    "oracle-swap-md-nohead": ["--kind", "vg", "--features", "oracle", *SHIPPED, "--swap", "1",
                              "--modality-dropout", "0.3", "--no-heading"],
    "oracle-swap-md-nohead-late": ["--kind", "vg", "--features", "oracle", *SHIPPED, "--swap", "1",
                                   "--modality-dropout", "0.3", "--no-heading", "--late"],
    "oracle-swap-md5-nohead": ["--kind", "vg", "--features", "oracle", *SHIPPED, "--swap", "1",
                               "--modality-dropout", "0.5", "--no-heading"],
    # the oracle with the perception backbone's heads: item_visible per view (what that view shows) for item_here
    "oracle-vis-swap-md-nohead": ["--kind", "vg", "--features", "oracle-visible", *SHIPPED, "--swap", "1",
                                  "--modality-dropout", "0.3", "--no-heading"],
    # + templated sentences on the training maps that can only be followed by looking (export/templates.py)
    "oracle-swap-md-nohead-t2k": ["--kind", "vg", "--features", "oracle", *SHIPPED, "--swap", "1",
                                  "--modality-dropout", "0.3", "--no-heading", "--templates", "2000"],
    # pixels: the perception backbone (generated worlds only) gives label posteriors, swapped like the oracle's labels
    "px-swap-md-nohead": ["--kind", "vg", "--features", "perception", *SHIPPED, "--swap", "1",
                          "--modality-dropout", "0.3", "--no-heading"],
    "px-swap-md-nohead-late": ["--kind", "vg", "--features", "perception", *SHIPPED, "--swap", "1",
                               "--modality-dropout", "0.3", "--no-heading", "--late"],
    # the same, the backbone's convolutions 2x2 stride 2 (tiles: fast in tract)
    "px-patch-swap-md-nohead": ["--kind", "vg", "--features", "perception", "--cnn", "patch", *SHIPPED, "--swap", "1",
                                "--modality-dropout", "0.3", "--no-heading"],
    # the shipped recipe, selecting and keeping a moving average of the weights (less selection noise)
    "px-patch-swap-md-nohead-ema": ["--kind", "vg", "--features", "perception", "--cnn", "patch", *SHIPPED,
                                    "--swap", "1", "--modality-dropout", "0.3", "--no-heading", "--ema", "0.995"],
    # the shipped recipe distilled from its own three seeds (teachers: px-patch-swap-md-nohead on the same fold)
    "px-patch-swap-md-nohead-kd": ["--kind", "vg", "--features", "perception", "--cnn", "patch", *SHIPPED,
                                   "--swap", "1", "--modality-dropout", "0.3", "--no-heading",
                                   "--distill-from", "px-patch-swap-md-nohead", "--distill", "0.5"],
    # a second generation: distilled from all six models of the two above (their ensemble: dev 74.81 over folds)
    "px-patch-swap-md-nohead-kd2": ["--kind", "vg", "--features", "perception", "--cnn", "patch", *SHIPPED,
                                    "--swap", "1", "--modality-dropout", "0.3", "--no-heading",
                                    "--distill-from", "px-patch-swap-md-nohead", "px-patch-swap-md-nohead-kd",
                                    "--distill", "0.5"],
    # the shipped recipe on a perception backbone trained on 800 generated worlds (held-out item in view 92-96 %)
    "px-patch800-swap-md-nohead": ["--kind", "vg", "--features", "perception", "--cnn", "patch", "--perception-worlds",
                                   "800", *SHIPPED, "--swap", "1", "--modality-dropout", "0.3", "--no-heading"],
    # the shipped recipe distilled from the two shipped models of the fold, grounded and language only (on grid the
    # distilled language-only model beats the grounded one; the language-only teacher reads the words as written).
    # Its nine recorded runs were taught by models/vg-* and models/lo-* of commit f7eedd7 (the vg models since
    # replaced by this configuration's own seeds: `git show f7eedd7:models/vg-grid/reference.pt`)
    "px-patch-swap-md-nohead-kdvl": ["--kind", "vg", "--features", "perception", "--cnn", "patch", *SHIPPED,
                                     "--swap", "1", "--modality-dropout", "0.3", "--no-heading",
                                     "--distill-from", "models/vg", "models/lo", "--distill", "0.5"],
    # the same recipe and teachers on the 800-world backbone (held-out item in view 91.9-95.5 %); each teacher reads
    # the features it was trained on (train.load_teachers), here the 400-world backbone's
    "px-patch800-swap-md-nohead-kdvl": ["--kind", "vg", "--features", "perception", "--cnn", "patch",
                                        "--perception-worlds", "800", *SHIPPED, "--swap", "1", "--modality-dropout",
                                        "0.3", "--no-heading", "--distill-from", "models/vg@f7eedd7",
                                        "models/lo@f7eedd7", "--distill", "0.5"],
    # the oracle taught by the kdvl recipe's two teachers, each reading its own features (the grounded one its
    # pixels, the language-only one none): the oracle alone stays below language only + 3 on grid and l
    "oracle-swap-md-nohead-kdvl": ["--kind", "vg", "--features", "oracle", *SHIPPED, "--swap", "1",
                                   "--modality-dropout", "0.3", "--no-heading", "--distill-from", "models/vg@f7eedd7",
                                   "models/lo@f7eedd7", "--distill", "0.5"],
    # the oracle taught by the teachers shipped since 840d35e (models/vg-*: the kdvl recipe's best seeds, test 70.59; the
    # same language-only models): stronger teachers than oracle-swap-md-nohead-kdvl's
    "oracle-swap-md-nohead-kdvl2": ["--kind", "vg", "--features", "oracle", *SHIPPED, "--swap", "1",
                                    "--modality-dropout", "0.3", "--no-heading", "--distill-from", "models/vg@840d35e",
                                    "models/lo@840d35e", "--distill", "0.5"],
    # the same teachers and kdvl2's own three seeds, the mean of five distributions (kdvl2's three deciding together
    # gain on dev over the seeds' mean: grid 73.91 against 72.46, l 73.83 against 73.02)
    "oracle-swap-md-nohead-kdvl3": ["--kind", "vg", "--features", "oracle", *SHIPPED, "--swap", "1",
                                    "--modality-dropout", "0.3", "--no-heading", "--distill-from",
                                    "oracle-swap-md-nohead-kdvl2", "models/vg@840d35e", "models/lo@840d35e",
                                    "--distill", "0.5"],
    # kdvl2 with the teachers' distribution weighted 0.8 instead of 0.5 (their ensembles beat the students on dev)
    "oracle-swap-md-nohead-kdvl2-d8": ["--kind", "vg", "--features", "oracle", *SHIPPED, "--swap", "1",
                                       "--modality-dropout", "0.3", "--no-heading", "--distill-from",
                                       "models/vg@840d35e", "models/lo@840d35e", "--distill", "0.8"],
    # kdvl2 with the encoder 150 wide each way and the decoder 300 (the paper's 100 and 200): kdvl2's three seeds
    # deciding together beat them alone on dev (grid +1.45, l +0.81), and students taught by them (kdvl3) did not
    # learn that gain; a wider student may hold more of what its teachers know
    "oracle-swap-md-nohead-kdvl2-w150": ["--kind", "vg", "--features", "oracle", *SHIPPED, "--swap", "1",
                                         "--modality-dropout", "0.3", "--no-heading", "--distill-from",
                                         "models/vg@840d35e", "models/lo@840d35e", "--distill", "0.5",
                                         "--encoder-hidden", "150"],
    # its fair baseline: language only at the same width
    "lo-w150": ["--kind", "lo", *SHIPPED, "--encoder-hidden", "150"],
    # kdvl2 with dropout 0.5 instead of the shipped 0.3 (chosen in the first session for the models without
    # features): the oracle's training loss falls far below language only's, so it may want more regularising
    "oracle-swap-md-nohead-kdvl2-do5": ["--kind", "vg", "--features", "oracle", "--dropout", "0.5", "--word-dropout",
                                        "0.1", "--swap", "1", "--modality-dropout", "0.3", "--no-heading",
                                        "--distill-from", "models/vg@840d35e", "models/lo@840d35e", "--distill", "0.5"],
    # kdvl2 also trained on each sentence joined with the next of its paragraph (data.chains): no model solves a
    # route of 8+ gold actions on grid or l, and the training half has few (single sentences of 8+: 3 %)
    "oracle-swap-md-nohead-kdvl2-ch": ["--kind", "vg", "--features", "oracle", *SHIPPED, "--swap", "1",
                                       "--modality-dropout", "0.3", "--no-heading", "--distill-from",
                                       "models/vg@840d35e", "models/lo@840d35e", "--distill", "0.5", "--chains"],
    # its fair baseline: language only with the same joined sentences
    "lo-ch": ["--kind", "lo", *SHIPPED, "--chains"],
    # the shipped pixel recipe (its teachers pinned: the models its runs were taught by) also trained on each sentence
    # joined with the next of its paragraph: the joined oracle won its rule (RESULTS, seventeenth session)
    "px-patch-swap-md-nohead-kdvl-ch": ["--kind", "vg", "--features", "perception", "--cnn", "patch", *SHIPPED,
                                        "--swap", "1", "--modality-dropout", "0.3", "--no-heading",
                                        "--distill-from", "models/vg@7c7ef63", "models/lo@7c7ef63", "--distill", "0.5",
                                        "--chains"],
    # the shipped recipe and teachers on the 800-world backbone (its item in view >= 90 % on every SAIL map)
    "px-patch800-swap-md-nohead-kdvl-ch": ["--kind", "vg", "--features", "perception", "--cnn", "patch",
                                           "--perception-worlds", "800", *SHIPPED, "--swap", "1", "--modality-dropout",
                                           "0.3", "--no-heading", "--distill-from", "models/vg@7c7ef63",
                                           "models/lo@7c7ef63", "--distill", "0.5", "--chains"],
    # the same on a second training of that backbone (pretraining seed 1, worlds seed 2): the control of
    # px-patch800w50-* (its first records were trained on branch exp-control's cdf0a5a, whose backbone had no seed in
    # its name)
    "px-patch800c1-swap-md-nohead-kdvl-ch": ["--kind", "vg", "--features", "perception", "--cnn", "patch",
                                             "--perception-worlds", "800", "--perception-seed", "1", *SHIPPED,
                                             "--swap", "1", "--modality-dropout", "0.3", "--no-heading",
                                             "--distill-from", "models/vg@7c7ef63", "models/lo@7c7ef63", "--distill",
                                             "0.5", "--chains"],
    # the same on a backbone half of whose views were warmed or cooled in each epoch (train.WARM; the issue's `tint`
    # moves along that axis), pretraining seed 1 (its first records were trained on branch exp-warm's ad3c94f, whose
    # backbone always warmed and had neither option in its name)
    "px-patch800w50-swap-md-nohead-kdvl-ch": ["--kind", "vg", "--features", "perception", "--cnn", "patch",
                                              "--perception-worlds", "800", "--warm", "0.5", "--perception-seed",
                                              "1", *SHIPPED, "--swap", "1", "--modality-dropout", "0.3",
                                              "--no-heading", "--distill-from", "models/vg@7c7ef63",
                                              "models/lo@7c7ef63", "--distill", "0.5", "--chains"],
    # the shipped recipe and teachers on a backbone of 800 generated worlds, 30 % of its views overexposed in each
    # epoch (train.OVEREXPOSURE): under `bright` a third of a SAIL frame's pixels clip, beyond the worlds' camera
    "px-patch800x30-swap-md-nohead-kdvl-ch": ["--kind", "vg", "--features", "perception", "--cnn", "patch",
                                              "--perception-worlds", "800", "--overexpose", "0.3", *SHIPPED, "--swap",
                                              "1", "--modality-dropout", "0.3", "--no-heading", "--distill-from",
                                              "models/vg@7c7ef63", "models/lo@7c7ef63", "--distill", "0.5",
                                              "--chains"],
    # kdvl2 with three sequences in ten trained through one wrong action and the fewest actions back to the route
    # (data.detour): teacher forcing only shows the gold route, while the beam scores poses off it
    "oracle-swap-md-nohead-kdvl2-dt3": ["--kind", "vg", "--features", "oracle", *SHIPPED, "--swap", "1",
                                        "--modality-dropout", "0.3", "--no-heading", "--distill-from",
                                        "models/vg@840d35e", "models/lo@840d35e", "--distill", "0.5",
                                        "--detours", "0.3"],
    # its fair baseline: language only with the same detours
    "lo-dt3": ["--kind", "lo", *SHIPPED, "--detours", "0.3"],
    # the shipped recipe and teachers, half the batches on the features of random-camera renders of the training maps
    # (render --perturb random: the generated worlds' camera ranges, not the five changes it is tested on)
    "px-patch-swap-md-nohead-kdvl-cam": ["--kind", "vg", "--features", "perception", "--cnn", "patch", *SHIPPED,
                                         "--swap", "1", "--modality-dropout", "0.3", "--no-heading", "--distill-from",
                                         "models/vg@f7eedd7", "models/lo@f7eedd7", "--distill", "0.5", "--camera",
                                         "0.5"],
    # the same, the grounded teacher reading the clean features in a camera batch (its target does not move with the
    # camera: the student learns to act on the camera's features as the teacher does on clean ones)
    "px-patch-swap-md-nohead-kdvl-camct": ["--kind", "vg", "--features", "perception", "--cnn", "patch", *SHIPPED,
                                           "--swap", "1", "--modality-dropout", "0.3", "--no-heading", "--distill-from",
                                           "models/vg@f7eedd7", "models/lo@f7eedd7", "--distill", "0.5", "--camera",
                                           "0.5", "--clean-teacher"],
    # the camera recipe with the stronger teachers shipped since 840d35e (the kdvl recipe's best seeds) and a quarter of
    # the batches on random-camera features: camct at half lost 1.94 points of clean dev on l, and the stronger teachers
    # lifted the oracle's mean dev by 0.38
    "px-patch-swap-md-nohead-kdvl2-camct25": ["--kind", "vg", "--features", "perception", "--cnn", "patch", *SHIPPED,
                                              "--swap", "1", "--modality-dropout", "0.3", "--no-heading",
                                              "--distill-from", "models/vg@840d35e", "models/lo@840d35e", "--distill",
                                              "0.5", "--camera", "0.25", "--clean-teacher"],
    # the fair baseline for kdvl: language only taught by the same two teachers (the grounded one reads its pixels)
    "lo-kdvl": ["--kind", "lo", *SHIPPED, "--distill-from", "models/vg@f7eedd7", "models/lo@f7eedd7",
                "--distill", "0.5"],
    # the fair baseline for the two above: language only, distilled from its own three seeds the same way
    "lo-kd": ["--kind", "lo", *SHIPPED, "--distill-from", "lo", "--distill", "0.5"],
    # the paper's recipe done honestly: frozen ImageNet EfficientNet-Lite0 features (no named columns: no swap)
    "lite0-md-nohead": ["--kind", "vg", "--features", "lite0", *SHIPPED, "--feat-dropout", "0.3",
                        "--modality-dropout", "0.3", "--no-heading"],
}


def run_dir(config, fold, seed):
    return RUNS / f"{config}-{fold}-s{seed}"


def recorded():
    if not RECORD.exists():
        return {}
    recs = [json.loads(line) for line in RECORD.read_text().splitlines() if line.strip()]
    return {(r["config"], r["heldout"], r["seed"]): r for r in recs}


def record(config, fold, seed):
    res = json.loads((run_dir(config, fold, seed) / "results.json").read_text())
    r = {"config": config, "heldout": fold, "seed": seed, "args": CONFIGS[config],
         "best_epoch": res["best_epoch"], "epochs_run": res["epochs_run"], "wall_time_seconds": res["wall_time_seconds"],
         "commit": res["commit"], "date": res["date"],
         **{k: round(v["success"], 4) for k, v in res["results"].items()},
         **{k + "_position": round(v["position_success"], 4) for k, v in res["results"].items()}}
    with open(RECORD, "a") as f:
        f.write(json.dumps(r) + "\n")
    return r


def command(config, fold, seed):
    return ["nice", "-n", "10", sys.executable, "-m", "export.train", "nav", *CONFIGS[config], "--heldout", fold,
            "--seed", str(seed), "--threads", "1", "--name", run_dir(config, fold, seed).name, "--out-dir", str(RUNS)]


def start(config, fold, seed):
    """Starts one training run in the background on one thread, its output appended to the run's stdout.log."""
    d = run_dir(config, fold, seed)
    d.mkdir(parents=True, exist_ok=True)
    with open(d / "stdout.log", "a") as log:  # the child holds its own descriptor
        return subprocess.Popen(command(config, fold, seed), cwd=data.ROOT, stdout=log, stderr=subprocess.STDOUT,
                                env=dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1"))


def run(configs, folds, seeds, parallel):
    for c in configs:
        if c not in CONFIGS:
            raise SystemExit(f"unknown configuration {c!r}; known: {', '.join(CONFIGS)}")
    done = recorded()
    todo = [(c, f, s) for s in seeds for c in configs for f in folds if (c, f, s) not in done]  # seed-major
    print(f"{len(todo)} runs to do ({len(done)} recorded)", flush=True)
    RUNS.mkdir(parents=True, exist_ok=True)
    live, t0, finished = [], time.time(), 0
    while todo or live:
        while todo and len(live) < parallel:
            job = todo.pop(0)
            live.append((job, start(*job)))
        time.sleep(5)
        for job, p in list(live):
            if p.poll() is None:
                continue
            live.remove((job, p))
            finished += 1
            if p.returncode == 0:
                r = record(*job)
                print(f"[{finished}/{finished + len(todo) + len(live)}] {job}: dev beam {r['dev_beam']:.4f} "
                      f"test beam {r['test_beam']:.4f} ({r['wall_time_seconds']:.0f}s, {time.time() - t0:.0f}s in all)",
                      flush=True)
            else:
                print(f"{job} failed (exit {p.returncode}): see {run_dir(*job) / 'stdout.log'}", flush=True)


def summary(recs=None):
    """{config: {fold: {"dev": [..], "test": [..]}}} over recorded seeds (beam, position + heading)."""
    recs = recs if recs is not None else list(recorded().values())
    out = {}
    for r in recs:
        d = out.setdefault(r["config"], {}).setdefault(r["heldout"], {"dev": [], "test": [], "seeds": []})
        d["dev"].append(r["dev_beam"]); d["test"].append(r["test_beam"]); d["seeds"].append(r["seed"])
    return out


def table():
    lines = ["| configuration | seeds (grid / jelly / l where they differ) | dev beam (mean over folds) | test grid | test jelly | test l | **test avg** |",
             "|---|---|---|---|---|---|---|"]
    mean = lambda xs: sum(xs) / len(xs)
    for c, folds in summary().items():
        if not all(f in folds for f in data.MAPS):
            continue
        counts = [len(folds[f]["test"]) for f in data.MAPS]
        n = counts[0] if len(set(counts)) == 1 else " / ".join(map(str, counts))  # per fold where they differ
        dev = mean([mean(folds[f]["dev"]) for f in data.MAPS])
        cells = [f"{100 * mean(folds[f]['test']):.2f} ({100 * min(folds[f]['test']):.1f}–{100 * max(folds[f]['test']):.1f})"
                 for f in data.MAPS]
        avg = mean([mean(folds[f]["test"]) for f in data.MAPS])
        lines.append(f"| {c} | {n} | {100 * dev:.2f} | " + " | ".join(cells) + f" | **{100 * avg:.2f}** |")
    return "\n".join(lines)


def reproduce(recs, parallel=2):
    """Trains recorded runs again, `parallel` at a time (a checkout that has their records, not their checkpoints:
    build/ is not committed), and returns their checkpoints; one thread and a seed make a run repeat itself exactly,
    and a run that does not repeat its record is refused, since the record is what chose it."""
    todo, live, out = list(recs), [], []
    while todo or live:
        while todo and len(live) < parallel:
            rec = todo.pop(0)
            config, fold, seed = rec["config"], rec["heldout"], rec["seed"]
            d = run_dir(config, fold, seed)
            print(f"{d / 'final.pt'} is missing: training seed {seed} of {config} on {fold} again (its record: dev beam "
                  f"{rec['dev_beam']:.4f}, best epoch {rec['best_epoch']}, {rec['wall_time_seconds']:.0f} s); log in "
                  f"{d / 'train.log'}", flush=True)
            live.append((rec, start(config, fold, seed)))
        rec, p = live[0]
        p.wait()
        live.pop(0)
        d = run_dir(rec["config"], rec["heldout"], rec["seed"])
        if p.returncode != 0:
            raise SystemExit(f"training {d.name} again failed (exit {p.returncode}): see {d / 'stdout.log'}")
        res = json.loads((d / "results.json").read_text())
        got = {"best_epoch": res["best_epoch"], **{k: round(v["success"], 4) for k, v in res["results"].items()}}
        differ = {k: (rec[k], got[k]) for k in ("best_epoch", "dev_beam", "test_beam") if rec[k] != got.get(k)}
        if differ:
            raise SystemExit(f"{d.name} trained again does not reproduce its record (recorded, now: {differ}): not shipped")
        out.append(d / "final.pt")
    return out


def ship(config, prefix, models=data.ROOT / "models", parallel=2, seeds=None, within=None):
    """Exports, per fold, the seed of `config` with the best dev beam success (never test) to models/<prefix>-<fold>;
    best seeds whose checkpoints are missing are trained again first, `parallel` at a time. `seeds` limits the choice to
    those seeds; `within` (points) to the seeds that lose at most that much dev success under each of `runtime
    robustness`'s camera changes (dev_drops). A fold with no such seed ships nothing on any fold."""
    import torch
    from .export import export_checkpoint
    never = f"{config} reads ground-truth labels (an upper bound, no camera): oracle runs are never shipped"
    if config in CONFIGS and feature_of(config)[1] == "oracle":
        raise SystemExit(never)
    if within is not None and config in CONFIGS and feature_of(config)[0] == "lo":
        raise SystemExit(f"--within: {config} is language only; it never looks, so no camera change can move it")
    done = recorded()
    runs = {}
    for fold in data.MAPS:
        runs[fold] = [r for (c, f, _), r in done.items() if c == config and f == fold and (seeds is None or r["seed"] in seeds)]
        if not runs[fold]:
            raise SystemExit(f"no recorded run of {config} on {fold}" + (f" among seeds {sorted(seeds)}" if seeds else "")
                             + ": run it first")
    every = [run_dir(config, fold, r["seed"]) / "final.pt" for fold in data.MAPS for r in runs[fold]]
    if any(torch.load(ck, map_location="cpu", weights_only=False).get("arch") == "oracle"
           for ck in every if ck.exists()):  # before training any again
        raise SystemExit(never)
    drops = dev_drops(config, runs, parallel) if within is not None else None
    chosen = pick(runs, drops, within)
    how = "" if within is None else f" among those within {within} points of dev under every camera change"
    checkpoint = {fold: run_dir(config, fold, best["seed"]) / "final.pt" for fold, best in chosen.items()}
    reproduce([dict(best, config=config, heldout=fold) for fold, best in chosen.items() if not checkpoint[fold].exists()],
              parallel)
    for fold, best in chosen.items():
        ck = checkpoint[fold]
        c = torch.load(ck, map_location="cpu", weights_only=False)
        c["name"] = f"{prefix}-{fold}"
        c["training"]["name"] = c["name"]
        c["training"]["selection"] += (f"; seed {best['seed']} of seeds {sorted(r['seed'] for r in runs[fold])} by dev "
                                       f"beam success{how} (configuration {config}, export/sweep.py)")
        torch.save(c, ck.with_name("ship.pt"))
        out = Path(models) / f"{prefix}-{fold}"
        diffs = export_checkpoint(ck.with_name("ship.pt"), out)
        print(f"{out}: seed {best['seed']} (dev beam {best['dev_beam']:.4f}), parity {diffs}", flush=True)


def pick(runs, drops=None, within=None):
    """Per fold, the run with the best dev beam success (a tie: the lower seed), among those whose every dev drop
    (drops[(fold, seed)]: change -> points) is at most `within`, when given; a fold with none is an error."""
    chosen = {}
    for fold, rs in runs.items():
        ok = rs if within is None else [r for r in rs if max(drops[(fold, r["seed"])].values()) <= within + 1e-9]
        if not ok:
            worst = ", ".join(f"seed {r['seed']} {c} -{v:.2f}" for r in rs
                              for c, v in [max(drops[(fold, r["seed"])].items(), key=lambda cv: cv[1])])
            raise SystemExit(f"{fold}: no seed keeps within {within} points of dev success under every camera change "
                             f"(worst: {worst}); nothing shipped")
        chosen[fold] = max(ok, key=lambda r: (r["dev_beam"], -r["seed"]))
    return chosen


def dev_drops(config, runs, parallel=2):
    """(fold, seed) -> {change: points of dev success lost}: each seed's three folds exported alone to
    build/robustness/<config>-s<seed>/vg-<fold> and run by `runtime robustness --split dev` (beam 10). Missing
    checkpoints are trained again first."""
    import torch
    from .export import export_checkpoint
    missing = [dict(r, config=config, heldout=fold) for fold, rs in runs.items() for r in rs
               if not (run_dir(config, fold, r["seed"]) / "final.pt").exists()]
    reproduce(missing, parallel)
    out = {}
    for seed in sorted({r["seed"] for rs in runs.values() for r in rs}):
        d = data.ROOT / "build" / "robustness" / f"{config}-s{seed}"
        folds = [fold for fold, rs in runs.items() if any(r["seed"] == seed for r in rs)]
        for fold in folds:
            ck = run_dir(config, fold, seed) / "final.pt"
            c = torch.load(ck, map_location="cpu", weights_only=False)
            c["name"] = c["training"]["name"] = f"vg-{fold}"
            torch.save(c, ck.with_name("robustness.pt"))
            export_checkpoint(ck.with_name("robustness.pt"), d / f"vg-{fold}")
        for stale in d.glob("vg-*"):  # a fold this seed has no run of
            if stale.name[3:] not in folds:
                shutil.rmtree(stale)
        report = d / "robustness-dev.json"
        print(f"seed {seed}: runtime robustness --models {d} --split dev", flush=True)
        data.runtime("robustness", "--models", d, "--split", "dev", "--json", report)
        for m in json.loads(report.read_text())["models"]:
            out[(m["heldout"], seed)] = {c["change"]: c["drop"] for c in m["conditions"] if c["change"] != "clean"}
    return out


def ensemble(configs, folds=data.MAPS, K=10):
    """Dev and test success of all trained seeds of `configs` deciding together (agent.Ensemble), per fold: what
    distillation from them (train.py --distill-from, the same seeds) could reach at best."""
    import torch
    from .agent import Agent, Ensemble, evaluate
    from .model import load_navigator
    from .train import load_features, trained_seeds
    torch.set_num_threads(1)
    features = {feature_of(c) for c in configs} - {("lo", None, None)}  # language only reads none
    if len(features) > 1:
        raise SystemExit(f"ensemble: {', '.join(configs)} read different features {sorted(features)}; "
                         "name configurations that share one")
    worlds, episodes = data.load_worlds(), data.load_episodes()
    out = {}
    for fold in folds:
        feats = load_features(fold, worlds, *list(features)[0][1:]) if features else None  # (features, Backbone)
        members = trained_seeds(configs, fold, RUNS)
        agents = [Agent(load_navigator(ck), data.Vocab(ck["vocab"]), worlds, feats if ck["kind"] == "vg" else None)
                  for _, ck in members]
        _, dev, test = data.splits(episodes, fold)
        out[fold] = {"members": [name for name, _ in members],
                     **{h: evaluate(Ensemble(agents), eps, K)["success"] for h, eps in (("dev", dev), ("test", test))}}
        print(f"{' + '.join(configs)} {fold} ({len(agents)} models): dev {100 * out[fold]['dev']:.2f} "
              f"test {100 * out[fold]['test']:.2f} (beam {K})", flush=True)
    return out


def feature_of(config):
    """(kind, features, train.Backbone) that a configuration's runs read (language only: ("lo", None, None)), or a
    shipped model prefix's (models/vg: its training record's)."""
    from .train import Backbone
    if config.startswith("models/"):
        from .train import shipped_file
        prefix, _, commit = config.partition("@")
        d = data.ROOT / f"{prefix}-{data.MAPS[0]}"
        if commit == "" and not (d / "training.json").exists():
            raise SystemExit(f"{d}/training.json is missing: name a shipped model prefix (models/vg, models/lo)")
        cfg = json.loads(shipped_file(d / "training.json", commit or None))["config"]
        if cfg["kind"] == "lo":
            return "lo", None, None
        return cfg["kind"], cfg.get("features", "cnn"), Backbone.of(cfg)
    if config not in CONFIGS:
        raise SystemExit(f"unknown configuration {config!r}; known: {', '.join(CONFIGS)}, or models/<prefix>")
    args = CONFIGS[config]
    def arg(flag, default):
        return args[args.index(flag) + 1] if flag in args else default
    if arg("--kind", "vg") == "lo":
        return "lo", None, None
    return arg("--kind", "vg"), arg("--features", "cnn"), Backbone.of_args(args)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=["run", "table", "ship", "ensemble"])
    ap.add_argument("configs", nargs="*")
    ap.add_argument("--folds", nargs="+", default=data.MAPS, choices=data.MAPS)
    ap.add_argument("--seeds", nargs="+", type=int, help=f"run: default {list(SEEDS)}; ship: the seeds to choose from "
                    "(default: every recorded one)")
    ap.add_argument("--parallel", type=int, default=2)
    ap.add_argument("--as", dest="prefix", default="vg", help="ship: model folder prefix (models/<prefix>-<fold>)")
    ap.add_argument("--models", type=Path, default=data.ROOT / "models",
                    help="ship: the folder to export into (one other than models/ to measure a candidate first)")
    ap.add_argument("--within", type=float, help="ship: choose only among seeds that lose at most this many points of "
                    "dev success under each camera change of `runtime robustness`")
    a = ap.parse_args()
    if a.what == "ship":
        for c in a.configs:
            ship(c, a.prefix, models=a.models, parallel=a.parallel, seeds=a.seeds, within=a.within)
    elif a.what == "ensemble":
        ensemble(a.configs, a.folds)
    elif a.what == "run":
        run(a.configs, a.folds, a.seeds or list(SEEDS), a.parallel)
    else:
        print(table())


if __name__ == "__main__":
    main()
