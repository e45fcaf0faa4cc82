"""bench/o2o.py end to end on the simulated office: 1 day of RBC data, a tiny WISMAQ pre-trained
offline, 1 simulated day of online fine-tuning through the ControlLoop, evaluations before/after."""

from __future__ import annotations

import json
import math

import torch

torch.set_num_threads(1)


def test_quick_o2o_one_day_end_to_end(tmp_path):
    from bench import o2o

    out = tmp_path / "o2o.json"
    res = o2o.main(["--json", str(out), "--quick", "--dataset-days", "1", "--offline-steps", "20",
                    "--online-days", "1", "--updates-per-tick", "1", "--hidden", "32", "32", "--ensemble", "2",
                    "--methods", "wismaq", "--work", str(tmp_path / "work")])
    saved = json.loads(out.read_text())
    assert (tmp_path / "o2o.png").is_file()
    # written by the script alone: its arguments, commit, code version, comfort model and seeds (issue #15 item 8)
    assert saved["argv"][:2] == ["--json", str(out)] and saved["command"].startswith("python bench/o2o.py --json")
    assert len(saved["git"]["commit"]) == 40 and saved["code_version"]["full"]
    assert saved["comfort_model"]["used"] in ("gbdt", "iso") and saved["seeds"]["data_offline_online"] == 0
    assert saved["methods"]["wismaq"]["offline_bundle_from_cache"] is False and "partial" not in saved
    curve = saved["methods"]["wismaq"]["curve"]
    assert [r["day"] for r in curve] == [0, 1]
    for row in curve:
        for k in ("energy_kwh", "tdis_kh_per_zone", "mean_reward"):
            assert math.isfinite(row[k]), (k, row)
    assert curve[1]["transitions"] > 1000 and curve[1]["updates"] > 100  # 160 ticks x ~15 zones
    # the SMA term's activity is counted over every online policy update (exact, not sampled)
    sma = saved["methods"]["wismaq"]["sma"]
    assert sma["form"] == "symmetric" and sma["policy_updates_online"] == curve[1]["sma_updates"] > 0
    assert 0.0 <= sma["ready_share"] <= 1.0 and 0.0 <= sma["active_share"] <= sma["ready_share"]
    assert saved["summary"]["wismaq"]["last5_mean"]["mean_reward"] == curve[1]["mean_reward"]
    r3 = saved["methods"]["wismaq"]["r3"]
    assert isinstance(r3["kept_pretrained_performance"], bool)
    assert math.isfinite(saved["rbc_eval"]["energy_kwh"])
    # the fine-tuned weights come back as a servable bundle with a warm-start checkpoint
    from policies.rl.bundle import load_bundle

    b = load_bundle(res["methods"]["wismaq"]["bundle"])
    assert "warmstart.pt" in b.manifest["files"] and b.manifest["hyperparameters"]["phase"] == "online"


def test_sma_activity_shares_per_evaluation_chunk():
    from bench.o2o import sma_activity

    tpd = 4
    curve = [{"day": 0}, {"day": 1}, {"day": 2}]
    snaps = {t: {"n_policy_updates_online": 10.0 * t, "n_sma_ready": 10.0 * t - min(t, 4) * 5, "n_sma_on": 2.0 * t,
                 "n_sma_term_sum": 0.5 * t, "q_sma": -3.0, "q_sma_ref": float("nan")} for t in range(1, 9)}
    tot = sma_activity(curve, snaps, tpd)
    assert curve[1]["sma_updates"] == 40 and curve[1]["sma_ready_share"] == 0.5 and curve[1]["sma_active_share"] == 0.2
    assert curve[2]["sma_updates"] == 40 and curve[2]["sma_ready_share"] == 1.0 and curve[2]["sma_active_share"] == 0.2
    assert curve[2]["train_q_sma"] == -3.0 and curve[2]["train_q_sma_ref"] is None
    assert tot == {"policy_updates_online": 80, "sma_ready": 60, "sma_on": 16, "ready_share": 0.75, "active_share": 0.2,
                   "mean_term_when_on": 0.25}


def test_offline_sma_counter_counts_and_restores():
    from bench.o2o import _count_offline_sma
    from policies.rl.wismaq import WISMAQ

    orig = WISMAQ.actor_loss
    with _count_offline_sma() as cnt:
        assert WISMAQ.actor_loss is not orig
        for t in (float("nan"), -0.5, 0.0, 0.25, 0.75):
            cnt.add(torch.tensor(t))
    assert WISMAQ.actor_loss is orig
    assert cnt.summary() == {"policy_updates": 5, "sma_ready": 4, "sma_on": 2, "ready_share": 0.8,
                             "active_share": 0.4, "mean_term_when_on": 0.5}
    from bench.o2o import parse_args

    assert parse_args(["--json", "x.json", "--sma-offline"]).sma_offline and not parse_args(["--json", "x.json"]).sma_offline
