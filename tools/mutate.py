"""Mutation check: apply each realistic bug below to the checkout, run the tests that should catch it, restore.

    python tools/mutate.py [--only NAME ...]

Prints one line per mutation (caught: a test went red; survived: every test passed) and a summary; exits 1
if any survived. Each mutation replaces one exact snippet of one file (it refuses to run if the snippet is
not there: the list must follow the code). The files are restored even when interrupted (Ctrl-C or a kill).
It edits the working tree while it runs: run nothing else from the checkout meanwhile.
"""
from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutation:
    name: str
    path: str
    old: str
    new: str
    tests: tuple[str, ...]


MUTATIONS = [
    Mutation("APM regression target is the class index", "fsn_plugin/nn/apm.py",
             "reg = ((expected - labels[keep]", "reg = ((expected - target[keep]", ("tests/test_nn.py",)),
    Mutation("collision pairs gated with | instead of &", "fsn_plugin/metrics.py",
             "(counts[first] & counts[second])", "(counts[first] | counts[second])", ("tests/test_metrics.py",)),
    Mutation("warm start copies trailing rows", "fsn_plugin/backbone.py",
             "value.copy_(src[: value.shape[0]])", "value.copy_(src[src.shape[0] - value.shape[0]:])",
             ("tests/test_hpnet_adapter.py", "tests/test_retrofit.py")),
    Mutation("HPNet latent from the first historical step", "adapters/fsn_hpnet/plugin.py",
             "captured.view(-1, H, K, D)[:, -1].mean(1)", "captured.view(-1, H, K, D)[:, 0].mean(1)",
             ("tests/test_hpnet_adapter.py",)),
    Mutation("Fréchet DP without its diagonal move", "fsn_plugin/score/frechet.py",
             "best = up if up < dg else dg", "best = up", ("tests/test_frechet.py",)),
    Mutation("HiVT prediction rotated the wrong way", "adapters/fsn_hivt/plugin.py",
             'torch.einsum("nkfj,nij->nkfi", local, frames)', 'torch.einsum("nkfj,nji->nkfi", local, frames)',
             ("tests/test_hivt.py", "tests/test_official_fixtures.py")),
    Mutation("HiVT loss target left in the scene frame", "adapters/fsn_hivt/plugin.py",
             "return torch.bmm(future, rotation_matrices(batch.rotate_angles[index])), valid", "return future, valid",
             ("tests/test_hivt.py", "tests/test_official_fixtures.py")),
    Mutation("HiVT regression loss summed per agent", "adapters/fsn_hivt/plugin.py",
             "/ scale).mean()", "/ scale).sum() / len(loc)", ("tests/test_hivt.py", "tests/test_official_fixtures.py")),
    Mutation("example prediction turned by -heading", "adapters/fsn_example/plugin.py",
             "scene = to_scene_frame(traj, batch.theta[index], batch.origin[index])",
             "scene = to_scene_frame(traj, -batch.theta[index], batch.origin[index])",
             ("tests/test_guards.py", "tests/test_example_adapter.py")),
    Mutation("evaluation blocks not aligned to the batch size", "fsn_plugin/protocol/engine.py",
             "chunks = -(-size // align)", "chunks, align = size, 1", ("tests/test_engine.py::test_aligned_blocks_cut_only_where_one_process_cuts_its_batches",)),
    Mutation("stages reused across code changes", "fsn_plugin/protocol/manifest.py",
             'entry.get("code") != self.code', "False", ("tests/test_manifest.py",)),
    Mutation("convergence rule keeps the last epoch, not the best", "fsn_plugin/protocol/training.py",
             "        for trained, weights in zip(modules, watch.best_weights):\n            trained.load_state_dict(weights)\n",
             "", ("tests/test_convergence.py::test_the_rule_stops_after_patience_epochs_without_a_relative_improvement_and_keeps_the_best",)),
    Mutation("LaKD distils into the better cut", "fsn_plugin/strategies/lakd.py",
             "torch.isfinite(current) & (current > good)", "torch.isfinite(current) & (current < good)",
             ("tests/test_strategies.py::test_lakd_distance_teacher_rule_and_kl_match_the_paper_on_hand_built_cases",)),
    Mutation("LaKD teacher latent not detached", "fsn_plugin/strategies/lakd.py",
             "good[key] = (distance, latent.detach())", "good[key] = (distance, latent)",
             ("tests/test_strategies.py::test_lakd_later_variants_distil_into_the_agents_they_predict_worse",)),
    Mutation("FLN never switches length in training", "fsn_plugin/strategies/fln.py",
             "            use_length(view.model, length)\n            loss, latent, _", "            loss, latent, _",
             ("tests/test_strategies.py::test_fln_trains_every_length_through_its_own_parameters_and_calibrates",)),
    Mutation("FLN loss without its calibration", "fsn_plugin/strategies/fln.py",
             '+ options["calibration_weight"] * calib}', "}",
             ("tests/test_strategies.py::test_fln_trains_every_length_through_its_own_parameters_and_calibrates",)),
    Mutation("FLN predicts every length with the longest's parameters", "fsn_plugin/strategies/fln.py",
             "    return backbone_predictor(harness, view, at_length=use_length)", "    return backbone_predictor(harness, view)",
             ("tests/test_strategies.py::test_fln_predicts_each_length_with_that_lengths_parameters",)),
    Mutation("rm trains on full histories", "fsn_plugin/strategies/rm.py",
             "return backbone_step(harness, view, lambda batch, samples: harness.random_lengths(view, batch, low, samples))",
             "return backbone_step(harness, view)", ("tests/test_strategies.py::test_rm_trains_on_truncated_histories",)),
    Mutation("reduce_mean returns the sum over ranks", "fsn_plugin/protocol/harness.py",
             "return summed[0] / summed[1]", "return summed[0]",
             ("tests/test_strategies.py::test_reduce_mean_is_the_mean_over_ranks_whatever_their_counts",)),
    Mutation("LaKD loss without its KD term", "fsn_plugin/strategies/lakd.py",
             '+ options["lambda_kl"] * kl}', "}",
             ("tests/test_strategies.py::test_lakd_later_variants_distil_into_the_agents_they_predict_worse",)),
]


def run(mutation: Mutation) -> tuple[bool, float]:
    """(caught, seconds): the mutation applied, its tests run, the file restored."""
    path = REPO / mutation.path
    original = path.read_text()
    if original.count(mutation.old) != 1:
        raise SystemExit(f"{mutation.path}: the snippet of {mutation.name!r} is not there exactly once")
    began = time.perf_counter()
    try:
        path.write_text(original.replace(mutation.old, mutation.new))
        result = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *mutation.tests],
                                cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    finally:
        path.write_text(original)
    return result.returncode != 0, time.perf_counter() - began


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", nargs="*", help="names (substrings) of the mutations to run")
    args = parser.parse_args()
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(143))  # a kill restores the file too (finally)
    chosen = [m for m in MUTATIONS if not args.only or any(part in m.name for part in args.only)]
    survived = 0
    for mutation in chosen:
        caught, seconds = run(mutation)
        survived += not caught
        print(f"{'caught  ' if caught else 'SURVIVED'} {mutation.name} ({mutation.path}; {seconds:.0f} s)", flush=True)
    print(f"{len(chosen) - survived} of {len(chosen)} mutations caught")
    sys.exit(1 if survived else 0)


if __name__ == "__main__":
    main()
