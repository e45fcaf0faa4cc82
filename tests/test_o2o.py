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
    curve = saved["methods"]["wismaq"]["curve"]
    assert [r["day"] for r in curve] == [0, 1]
    for row in curve:
        for k in ("energy_kwh", "tdis_kh_per_zone", "mean_reward"):
            assert math.isfinite(row[k]), (k, row)
    assert curve[1]["transitions"] > 1000 and curve[1]["updates"] > 100  # 160 ticks x ~15 zones
    r3 = saved["methods"]["wismaq"]["r3"]
    assert isinstance(r3["kept_pretrained_performance"], bool)
    assert math.isfinite(saved["rbc_eval"]["energy_kwh"])
    # the fine-tuned weights come back as a servable bundle with a warm-start checkpoint
    from policies.rl.bundle import load_bundle

    b = load_bundle(res["methods"]["wismaq"]["bundle"])
    assert "warmstart.pt" in b.manifest["files"] and b.manifest["hyperparameters"]["phase"] == "online"
