"""benchmarks.learned_policy's verdicts on hand-made records: a saturated cell counts
against the best analytic baseline and the local MPC, summed over its cases."""

from __future__ import annotations

from benchmarks.learned_policy import ANALYTIC, MPCS, cells, targets


def record(case: str, sum_e2: float, collided: bool = False) -> dict:
    scenario, ordering, limits, n, seed = case.split("/")
    return {"case": case, "scenario": scenario, "ordering": ordering, "limits": limits, "n_trucks": int(n[1:]),
            "seed": int(seed[1:]), "sum_e2": sum_e2, "rms_max": 0.01, "peak_max": 0.02, "collided": collided,
            "min_gap": 5.0, "steps": 300}


CASES = ("hard_brake/ascending/tight/n4/s10", "sinusoid/ascending/tight/n4/s10", "thesis/homogeneous/unlimited/n4/s10")


def measurement(policy_e2: tuple[float, ...], collided: bool = False) -> dict:
    refs = {"static_feedback": (30.0, 1.0, 0.1), "cacc": (50.0, 5.0, 0.1), "acc": (90.0, 9.0, 0.1),
            "mpc_local": (10.0, 2.0, 0.1), "mpc": (5.0, 1.0, 0.1), "optimum": (1.0, 0.5, 0.1)}
    records = {name: [record(c, e) for c, e in zip(CASES, refs[name])] for name in (*ANALYTIC, *MPCS, "optimum")}
    records["policy"] = [record(c, e, collided and i == 0) for i, (c, e) in enumerate(zip(CASES, policy_e2))]
    records["policy+filter"] = [record(c, e) for c, e in zip(CASES, policy_e2)]
    return {"records": records, "episodes": len(CASES), "thesis": {CASES[2]: record(CASES[2], 0.1)}}


def verdicts(m: dict) -> dict:
    return {row["target"]: row for row in targets(m)}


def test_cells_sum_their_cases():
    summed = cells([record(c, 2.0) for c in CASES])
    assert summed["ascending/tight"] == {"sum_e2": 4.0, "collisions": 0, "episodes": 2, "limits": "tight"}


def test_saturated_cell_verdicts():
    # the cell's sum: 20 + 1 = 21 < 31 (static feedback's) and 21 / 12 (local MPC's) < 3
    good = verdicts(measurement((20.0, 1.0, 0.1)))
    assert good["saturated cells with sum e^2 below the best analytic baseline's"]["met"]
    assert good["saturated cells within 3x of the local MPC's sum e^2"]["met"]
    # equal to the static feedback is not below it; 31 / 12 still within 3x
    equal = verdicts(measurement((30.0, 1.0, 0.1)))
    assert not equal["saturated cells with sum e^2 below the best analytic baseline's"]["met"]
    assert equal["saturated cells within 3x of the local MPC's sum e^2"]["met"]
    far = verdicts(measurement((40.0, 1.0, 0.1), collided=True))  # 41 / 12 > 3
    assert not far["saturated cells within 3x of the local MPC's sum e^2"]["met"]
    assert far["collisions without the filter (reported)"]["value"] == "1/3"
