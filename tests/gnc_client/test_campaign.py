"""Monte-Carlo campaigns on Dask: results stream to results.jsonl, resume skips finished runs,
a crashed run is recorded with its reason, and statistics are right."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gnc_client.embedded_server import free_port_block
from gnc_client.campaign import (SEED_SETS, append_result, campaign_statistics, execute_run, read_results,
                                 run_campaign, run_seed)
from scenes.schema import SCENES_DIR, load_scene, scene_identity
from sensor_server.app import build_backends
from sensor_server.daemon import start_in_thread

SCENE = str(SCENES_DIR / "test_small.toml")


TOKEN = "campaign-test-token"


def token_file(directory: Path, token: str = TOKEN) -> str:
    path = directory / "token"
    path.write_text(token + "\n")
    path.chmod(0o600)
    return str(path)


@pytest.fixture(scope="module")
def shared_server():
    """A shared daemon that wants a token, as one on a non-loopback address does."""
    base = free_port_block()
    daemon = start_in_thread(build_backends(load_scene(SCENE)), base_port=base, token=TOKEN)
    try:
        yield f"127.0.0.1:{base}"
    finally:
        daemon.stop()


def test_run_seeds_are_stable_and_distinct():
    seeds = [run_seed(7, i) for i in range(100)]
    assert seeds == [run_seed(7, i) for i in range(100)]
    assert len(set(seeds)) == 100


def test_tuning_seeds_are_the_seeds_campaigns_always_used():
    # The first runs of the test scene (seed 7) and the default scene's seed, as drawn before seed sets existed:
    # seed_sequence(scene seed, "campaign.run", run) as one uint32.
    from scenes.seeding import seed_sequence

    for scene_seed in (7, load_scene(None).seed):
        old = [int(seed_sequence(scene_seed, "campaign.run", i).generate_state(1, dtype=np.uint32)[0]) for i in range(50)]
        assert [run_seed(scene_seed, i) for i in range(50)] == old
        assert [run_seed(scene_seed, i, "tune") for i in range(50)] == old


def test_tuning_and_evaluation_seed_streams_are_disjoint_and_deterministic():
    n = 10_000
    for scene_seed in (0, 7, 42, 2024, 2**31 - 1):
        tune = [run_seed(scene_seed, i, "tune") for i in range(n)]
        evals = [run_seed(scene_seed, i, "eval") for i in range(n)]
        assert not set(tune) & set(evals), f"scene seed {scene_seed}: the streams share a seed"
        assert len(set(evals)) == n          # 62 bits of draw: no repeats in practice
        # By construction: tuning seeds are 32-bit, evaluation seeds from 2**32 to the schema's 2**63 - 1.
        assert max(tune) < 2**32 <= min(evals) and max(evals) <= 2**63 - 1
        assert evals[:100] == [run_seed(scene_seed, i, "eval") for i in range(100)]
    # The eval stream of one scene seed does not reuse another's.
    assert not {run_seed(7, i, "eval") for i in range(1000)} & {run_seed(8, i, "eval") for i in range(1000)}
    with pytest.raises(ValueError, match="seed set must be one of tune, eval"):
        run_seed(7, 0, "test")
    assert SEED_SETS == ("tune", "eval")


def test_an_evaluation_seed_is_a_valid_scene_seed():
    from scenes.schema import replace_seed

    scene = replace_seed(load_scene(SCENE), run_seed(7, 0, "eval"))
    assert scene.seed == run_seed(7, 0, "eval")


def test_resuming_with_another_seed_set_is_refused(tmp_path):
    # Records from before seed sets were named count as the tuning set.
    append_result(tmp_path, {"run": 0, "seed": run_seed(7, 0), "success": True})
    with pytest.raises(ValueError, match=r"results\.jsonl: holds runs of seed set tune; resuming it with "
                                         r"--seed-set eval would mix the sets"):
        run_campaign(SCENE, runs=1, out_dir=tmp_path, seed_set="eval", progress=False)
    with pytest.raises(ValueError, match="--seed-set must be one of tune, eval"):
        run_campaign(SCENE, runs=1, out_dir=tmp_path, seed_set="evaluation", progress=False)
    # The same set resumes: nothing left to run, the summary names the set.
    stats = run_campaign(SCENE, runs=1, out_dir=tmp_path, seed_set="tune", progress=False)
    assert stats["seed_set"] == "tune" and json.loads((tmp_path / "summary.json").read_text())["seed_set"] == "tune"


def test_crashed_run_is_a_record_not_an_exception(tmp_path):
    rec = execute_run(SCENE, 3, 1234, str(tmp_path), "127.0.0.1:1")  # nothing listens there
    assert rec["run"] == 3 and rec["seed"] == 1234
    assert rec["success"] is False
    assert rec["failure_reason"].startswith("crashed:")


def test_a_worker_whose_scene_differs_records_the_run_as_failed_without_flying(tmp_path):
    rec = execute_run(SCENE, 0, 1234, str(tmp_path), None, "test_small.toml", "0" * 64)
    assert rec["success"] is False and "on this worker has SHA-256" in rec["failure_reason"]
    assert not (tmp_path / "runs").exists()


def test_a_shared_server_token_is_read_on_the_worker_and_a_wrong_one_fails_the_run(tmp_path, shared_server):
    wrong = tmp_path / "wrong"
    wrong.mkdir()
    rec = execute_run(SCENE, 0, 1234, str(tmp_path), shared_server, token_file=token_file(wrong, "not-the-token"))
    assert rec["success"] is False and rec["failure_reason"].startswith("crashed:")
    assert "token" in rec["failure_reason"].lower(), rec["failure_reason"]


def test_campaign_token_file_is_checked_before_any_run(tmp_path):
    with pytest.raises(ValueError, match="--token-file is for a shared server"):
        run_campaign(SCENE, runs=1, out_dir=tmp_path / "a", token_file=token_file(tmp_path), progress=False)
    loose = tmp_path / "loose"
    loose.write_text(TOKEN)
    loose.chmod(0o644)
    with pytest.raises(ValueError, match="lets group or others read"):
        run_campaign(SCENE, runs=1, out_dir=tmp_path / "b", server="127.0.0.1:1", token_file=str(loose),
                     progress=False)
    assert not (tmp_path / "b" / "results.jsonl").exists()


def test_torn_last_line_is_ignored_and_the_next_record_starts_clean(tmp_path):
    append_result(tmp_path, {"run": 0, "success": True})
    with open(tmp_path / "results.jsonl", "a") as f:
        f.write('{"run": 1, "succ')  # killed mid-write
    append_result(tmp_path, {"run": 2, "success": False})
    runs = [r["run"] for r in read_results(tmp_path)]
    assert runs == [0, 2]


def test_statistics_against_hand_computed_values():
    recs = [{"run": i, "success": e <= 50, "landed": True, "distance_to_nominal_m": e, "landing_error_m": e / 10,
             "fuel_used_kg": 10.0 + i, "nav_position_error_at_touchdown_m": 1.0, "touchdown_from_chosen_ground_m": g}
            for i, (e, g) in enumerate([(5.0, 0.5), (10.0, None), (20.0, 1.5), (60.0, 0.3)])]
    recs.append({"run": 4, "success": False, "landed": False, "failure_reason": "crashed: boom"})
    st = campaign_statistics(recs, 50.0)
    ground = st["touchdown_from_chosen_ground_m"]     # only the runs where a map chose a site
    assert ground["runs"] == 3 and ground["p50"] == pytest.approx(0.5) and ground["max"] == 1.5
    assert st["runs"] == 5 and st["successes"] == 3 and st["success_rate"] == pytest.approx(0.6)
    # CEP and the distance percentiles are about the nominal target; precision beside them
    assert st["cep_m"] == pytest.approx(np.median([5.0, 10.0, 20.0, 60.0]))
    assert st["distance_to_nominal_m"]["max"] == 60.0
    assert st["distance_to_nominal_m"]["p90"] == pytest.approx(np.percentile([5.0, 10.0, 20.0, 60.0], 90))
    assert st["landing_error_m"]["p50"] == pytest.approx(np.median([0.5, 1.0, 2.0, 6.0]))
    assert st["failures"]["crashed"] == 1


@pytest.mark.slow
def test_campaign_runs_on_dask_resumes_and_keeps_finished_runs(tmp_path, shared_server):
    out = tmp_path / "campaign"
    stats = run_campaign(SCENE, runs=2, out_dir=out, workers=2, server=shared_server, progress=False,
                         token_file=token_file(tmp_path))
    identity = scene_identity(load_scene(SCENE))
    records = read_results(out)
    assert sorted(r["run"] for r in records) == [0, 1]
    assert all(r["seed"] == run_seed(load_scene(SCENE).seed, r["run"]) for r in records)
    assert all(r["seed_set"] == "tune" for r in records)
    assert stats["runs"] == 2
    # Whatever the landings' outcome, each record is a full summary, never a crash.
    for r in records:
        assert "landed" in r and "landing_error_m" in r and "distance_to_nominal_m" in r and "versions" in r
        # the scene is named as given, with its digest, never by an absolute machine path
        assert r["scene"] == identity["path"] and not Path(r["scene"]).is_absolute()
        assert r["scene_sha256"] == identity["sha256"]
        assert not str(r.get("failure_reason") or "").startswith(("crashed", "worker lost")), r["failure_reason"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"] == 2 and (out / "campaign.png").stat().st_size > 0
    # A "killed" campaign: drop run 1 and leave a torn line, then run the same command again.
    lines = (out / "results.jsonl").read_text().splitlines()
    keep = [ln for ln in lines if json.loads(ln)["run"] == 0]
    (out / "results.jsonl").write_text(keep[0] + "\n" + '{"run": 1, "tor')
    run_campaign(SCENE, runs=2, out_dir=out, workers=1, server=shared_server, progress=False,
                 token_file=token_file(tmp_path))
    again = read_results(out)
    assert sorted(r["run"] for r in again) == [0, 1]
    first = [r for r in again if r["run"] == 0]
    assert len(first) == 1 and first[0] == [r for r in records if r["run"] == 0][0]
