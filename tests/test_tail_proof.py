"""The proved tail (issue #12, A4 + A5 + A7): a certificate whose ``tail.proved`` is true, re-proved from
scratch, and refused when any part of the claim is forged; old formats refused with "re-certify".

islands:3 is the built-in map on which the tail closes (backup at 1 m/s, |e| ≤ 0.03 m/s: the map's
``ISLANDS_BACKUP``); paper's Van der Pol does not close (its sharpest bends), and says why.
"""

import json
import re

import numpy as np
import pytest

from followset.certificate import (TAIL_REFINE, TAIL_SPLITS, TAIL_Y_SPLITS, Certificate, CertificateError,
                                   cached_certificate, tail_cell_checks, tail_problem, verify, verify_certificate)
from followset.error_set import SampledErrorSet, sampled_error_set
from followset.mapspec import ISLANDS_BACKUP, load_map
from followset.viability import split_cells

from forgery import forge


@pytest.fixture(scope="module")
def islands(tmp_path_factory):
    spec = load_map("islands:3")
    cert = cached_certificate(spec)
    path = tmp_path_factory.mktemp("tail") / "islands3.cert"
    cert.save(path)
    return spec, cert, path


def test_islands_tail_is_proved_and_every_claim_holds(islands):
    spec, cert, _ = islands
    tail, man = cert.manifest["tail"], cert.manifest
    assert spec.backup == ISLANDS_BACKUP
    assert tail["proved"] is True and tail["reason"] == ""
    es = cert.error_set
    assert isinstance(es, SampledErrorSet) and es.e_max == 0.03 and float(es.h) == 0.1
    assert tail["D_max"] == es.D_max and tail["disturbance"] == es.e_max
    assert 0 < tail["zoh_sup"] <= es.D_max                         # the worst kept cell is within the budget
    R, V = cert.robust_cells, cert.viable_cells
    assert len(R) == tail["robust_cells"] > 0 and man["viable"]["time"] in ("rescaled", "real")
    # every V cell lies in R's cells (the raster check of verify, here by containment of the centres)
    cen = V.mean(axis=2)
    inR = ((cen[:, None, 0] >= R[None, :, 0, 0]) & (cen[:, None, 0] <= R[None, :, 0, 1])
           & (cen[:, None, 1] >= R[None, :, 1, 0]) & (cen[:, None, 1] <= R[None, :, 1, 1])).any(axis=1)
    assert inR.all()
    # a sample of R's cells re-checked here (verify re-checks all of them)
    tp = tail_problem(spec, cert.backup_speed)
    pick = R[np.linspace(0, len(R) - 1, 40).astype(int)]
    chk = tail_cell_checks(tp, pick)
    assert chk["actuator"].all() and np.all(chk["zoh"] <= es.D_max)
    # cells of the INSIDE paving left out of R really fail a check
    cells = split_cells(cert.paving.inside, man["viable"]["cell_size"])
    known = {c.tobytes() for c in np.ascontiguousarray(R)}
    out = np.array([c for c in np.ascontiguousarray(cells) if c.tobytes() not in known][:40])
    if len(out):
        chk = tail_cell_checks(tp, out)
        assert np.all(~chk["actuator"] | (chk["zoh"] > es.D_max))


def test_the_cheap_first_levels_prove_exactly_what_the_full_level_and_the_cheap_ones_prove(islands, monkeypatch):
    """TAIL_LEVELS runs a cell's next level only while the previous ones did not prove it (and its first bound is
    within TAIL_HOPELESS × D_max): its verdicts are the union of each level's own verdicts on those cells, and its
    D̄ is the smallest bound of the levels it ran (each a valid bound). The box levels alone here: the islands'
    loiter is rotation-equivariant, and with its centre S6-R comes first (the last part of this test)."""
    from followset.certificate import TAIL_HOPELESS, TAIL_LEVELS, _cell_intervals
    from followset.error_set import cell_radii, radial_zoh_bound, sampled_zoh_bound
    from followset.fields import Loiter
    spec, cert, _ = islands
    tp = tail_problem(spec, cert.backup_speed)
    center = tp["field"].rotation_center()
    assert center is not None
    monkeypatch.setattr(Loiter, "rotation_center", lambda self: None)
    cells = split_cells(cert.paving.inside, cert.manifest["viable"]["cell_size"])
    cells = cells[np.linspace(0, len(cells) - 1, 120).astype(int)]
    D_max = float(tp["error_set"].D_max)
    y1, y2 = _cell_intervals(cells)
    own = [np.asarray(sampled_zoh_bound(tp["field"], y1, y2, tp["error_set"], tp["envelope"], s, ys, refine=r))
           for s, ys, r in TAIL_LEVELS]
    assert len(TAIL_LEVELS) >= 2 and TAIL_LEVELS[-1] == (TAIL_SPLITS, TAIL_Y_SPLITS, TAIL_REFINE)
    chk = tail_cell_checks(tp, cells)
    act = chk["actuator"]
    tried = own[0] <= TAIL_HOPELESS * D_max
    proved = ((own[0] <= D_max) | (tried & np.any([d <= D_max for d in own[1:]], axis=0))) & act
    assert np.array_equal(chk["zoh"] <= D_max, proved)
    assert np.all(chk["zoh"][act] >= np.min(own, axis=0)[act])
    assert (own[0] <= D_max).sum() < (own[-1] <= D_max).sum() <= proved.sum()   # the levels differ here
    # with the centre: S6-R's bound wherever it applies (finite), the box cascade only where it does not
    monkeypatch.undo()
    radial = radial_zoh_bound(tp["field"], *cell_radii(center, y1, y2), tp["error_set"], tp["envelope"], TAIL_SPLITS)
    both = tail_cell_checks(tp, cells)
    fin = act & np.isfinite(radial)
    assert fin.sum() > 0.9 * act.sum()
    assert np.array_equal(both["zoh"][fin], radial[fin])
    assert np.array_equal(both["zoh"][act & ~fin], chk["zoh"][act & ~fin])
    assert (both["zoh"] <= D_max).sum() >= proved.sum()
    assert np.median(both["zoh"][fin]) < 0.8 * np.median(chk["zoh"][fin])         # and its bounds are tighter


def test_islands_certificate_verifies_from_scratch(islands):
    spec, _, path = islands
    report = verify(path, spec)
    assert report["valid"]


def _cell_outside_R(cert, spec):
    """An INSIDE cell that fails the tail checks (a forger's candidate for R)."""
    cells = split_cells(cert.paving.inside, cert.manifest["viable"]["cell_size"])
    known = {c.tobytes() for c in np.ascontiguousarray(cert.robust_cells)}
    out = np.array([c for c in np.ascontiguousarray(cells) if c.tobytes() not in known])
    return out[:1]


def test_forged_tail_claims_are_refused(islands, tmp_path):
    spec, cert, path = islands

    def bigger_budget(d, man):
        man["tail"]["D_max"] = man["tail"]["D_max"] * 4
    bad = forge(path, tmp_path / "budget.cert", bigger_budget)
    with pytest.raises(CertificateError, match="D_max") as e:
        verify(bad, spec)
    assert e.value.code == 5

    def error_set_of_another_radius(d, man):
        es = SampledErrorSet.from_dict(man["error_set"])
        man["error_set"] = sampled_error_set(es.ellipsoid, 0.3, 0.1).to_dict()
    bad = forge(path, tmp_path / "radius.cert", error_set_of_another_radius)
    with pytest.raises(CertificateError, match="error_set") as e:
        verify(bad, spec)
    assert e.value.code == 5

    extra = _cell_outside_R(cert, spec)
    assert len(extra) == 1

    def failing_cell_in_R(d, man):
        d["robust"] = np.concatenate([d["robust"], extra])
        man["tail"]["robust_cells"] += 1
    bad = forge(path, tmp_path / "robust.cert", failing_cell_in_R)
    with pytest.raises(CertificateError, match="fails the tail proof") as e:
        verify(bad, spec)
    assert e.value.code == 5

    def real_time_without_tail(d, man):
        man["tail"]["proved"] = False
        man["viable"]["time"] = "real"
    bad = forge(path, tmp_path / "time.cert", real_time_without_tail)
    with pytest.raises(CertificateError, match="viable.time") as e:
        verify(bad, spec)
    assert e.value.code == 4


@pytest.mark.parametrize("old", ["followset.certificate/1", "followset.certificate/2"])
def test_old_formats_are_refused_with_re_certify(islands, tmp_path, old):
    spec, _, path = islands

    def downgrade(d, man):
        man["format"] = old
    bad = forge(path, tmp_path / "old.cert", downgrade)
    with pytest.raises(CertificateError, match="re-certify") as e:
        Certificate.load(bad, spec)
    assert e.value.code == 4


def test_paper_tail_is_not_proved_and_says_where_and_why():
    spec = load_map("paper")
    cert = cached_certificate(spec)
    tail = cert.manifest["tail"]
    assert tail["proved"] is False
    assert "limit cycle" in tail["reason"] and "D_max" in tail["reason"]
    assert tail["dropped_actuator"] + tail["dropped_zoh"] > 0 and tail["D_max"] == cert.error_set.D_max
    # the reason's figure is the failing cells' smallest bound (above D_max), not the cycle's smallest bound
    m = re.search(r"ZOH bound of the failing cells (\S+) or more \(of all of them (\S+) or more\) vs D_max (\S+) ",
                  tail["reason"])
    assert m, tail["reason"]
    failing, smallest, D_max = (float(x) for x in m.groups())
    assert failing > D_max and smallest <= failing and smallest == pytest.approx(tail["zoh_min"], rel=1e-2)
    # the unproved certificate keeps the exact-flow V (no disturbance) and says so
    assert cert.manifest["viable"]["time"] == "rescaled"
    json.dumps(cert.manifest)                                      # the reason is plain JSON text
    assert verify_certificate(cert, spec)["valid"]


def test_the_actuator_cascade_proves_the_union_of_its_levels_and_a4_does_not_bind_on_paper():
    """A4 per cell runs ACTUATOR_LEVELS cheapest first: a cell passes iff one level proves it (each level's verdict
    is a proof on its own). On paper's limit cycle, the former last level (2 error splits, no y split) fails cells
    that the finer levels prove: there A4 is the enclosure's looseness, not a lack of authority, and the tail proof
    then stops at the ZOH bound (A5), which the certificate's reason names."""
    from followset.certificate import ACTUATOR_LEVELS, _actuator_checks, _cell_intervals, _cycle_cells
    from followset.error_set import actuator_feasible
    spec = load_map("paper")
    cert = cached_certificate(spec)
    tp = tail_problem(spec, cert.backup_speed)
    cells = split_cells(cert.paving.inside, cert.manifest["viable"]["cell_size"])
    cyc = cells[_cycle_cells(spec.field, cells)]
    assert len(cyc) > 100
    y1, y2 = _cell_intervals(cyc)
    own = [np.asarray(actuator_feasible(tp["field"], y1, y2, tp["error_set"].region, tp["envelope"], s, ys), bool)
           for s, ys in ACTUATOR_LEVELS]
    chk = _actuator_checks(tp, cyc)
    assert np.array_equal(chk, np.any(own, axis=0))
    former = own[0] | own[1]                            # levels (1, 1) and (2, 1): the cascade before
    assert ACTUATOR_LEVELS[:2] == ((1, 1), (TAIL_SPLITS, 1))
    assert (~former).sum() > 0 and chk.all()
    fresh = tail_cell_checks(tp, cyc[:8])               # A4 holds there, the ZOH bound decides
    assert fresh["actuator"].all() and np.all(np.isfinite(fresh["zoh"]))


@pytest.fixture(scope="module")
def harbor_tight():
    """harbor's west-south loiter with |e| ≤ 0.02 m/s (the map's member ``west-south-tight``), certified."""
    spec = dict(load_map("harbor").members())["west-south-tight"]
    return spec, cached_certificate(spec)


def test_harbor_tight_loiter_proves_its_tail_by_the_radial_bound(harbor_tight, monkeypatch):
    """The rotation-equivariant route (S6-R) closes A5 where the box route does not: the member's tail is proved,
    verify re-proves it from scratch, and without the symmetry (rotation_center → None) the same certificate's
    cycle cells fail the ZOH bound."""
    from followset.certificate import _cycle_cells, certify
    from followset.fields import Loiter
    spec, cert = harbor_tight
    tail = cert.manifest["tail"]
    assert tail["proved"] is True and cert.manifest["viable"]["time"] in ("rescaled", "real")
    assert 0 < tail["zoh_sup"] <= tail["D_max"]
    assert verify_certificate(cert, spec)["tail_proved"] is True
    tp = tail_problem(spec, cert.backup_speed)
    cells = split_cells(cert.paving.inside, cert.manifest["viable"]["cell_size"])
    cyc = cells[_cycle_cells(spec.field, cells)]
    radial = tail_cell_checks(tp, cyc)["zoh"]
    assert np.all(radial <= tp["error_set"].D_max)
    # a set that passes: stop_at_failure changes nothing
    same = tail_cell_checks(tp, cyc, stop_at_failure=True)
    assert np.array_equal(same["zoh"], radial) and same["unrefined"] == 0
    monkeypatch.setattr(Loiter, "rotation_center", lambda self: None)
    boxed = tail_cell_checks(tp, cyc)["zoh"]
    D_max = tp["error_set"].D_max
    assert np.all(radial <= boxed) and np.mean(boxed > D_max) > 0.5
    # a set that fails: stop_at_failure decides the same (some cell above D_max) refining fewer cells; a refined
    # cell has the full cascade's bound bit for bit, an unrefined one its first level's (valid, never smaller)
    stopped = tail_cell_checks(tp, cyc, stop_at_failure=True)
    assert (stopped["zoh"] > D_max).any() and stopped["unrefined"] > 0
    assert np.all(stopped["zoh"] >= boxed) and (stopped["zoh"] != boxed).sum() <= stopped["unrefined"]
    assert np.array_equal(stopped["actuator"], tail_cell_checks(tp, cyc)["actuator"])
    plain = certify(spec, progress=False)
    assert plain.manifest["tail"]["proved"] is False and "ZOH bound" in plain.manifest["tail"]["reason"]


def test_proved_only_shield_uses_proved_members_and_refuses_without_one(harbor_tight):
    """ShieldConfig.proved_only: the harbor member with a proved tail drives, every step verified, no violation;
    the map's own backup alone (tail unproved) is refused, naming the parameter and why."""
    from followset.family import Family, FamilyMember
    from trailer_env import TankTrailerEnv
    from trailer_env.config import ShieldConfig
    from trailer_env.policies import RandomPolicy
    from trailer_env.shield import FollowSetShield
    spec, cert = harbor_tight
    harbor = load_map("harbor")
    fam = Family(harbor.name, harbor.content_hash(), (FamilyMember("west-south-tight", spec, cert),))
    env = FollowSetShield(TankTrailerEnv(map="harbor"), certificate=fam, config={"proved_only": True})
    assert [m.name for m in env.members] == ["west-south-tight"] and env.verified
    pol = RandomPolicy(4)
    obs, info = env.reset(seed=11)
    steps = cost = 0
    for _ in range(200):
        obs, r, term, trunc, info = env.step(pol(env))
        steps += 1
        cost += info["cost"]
        assert info["shield"]["verified"] is True and info["shield"]["backup"] == "west-south-tight"
        if term or trunc:
            break
    assert steps > 20 and cost == 0
    for config in ({"proved_only": True}, None):                 # None: the default refuses it too
        with pytest.raises(ValueError, match=r"no backup of map 'harbor' proves its tail.*main: the tail proof.*"
                                             r"shield=\{'proved_only': False\}"):
            FollowSetShield(TankTrailerEnv(map="harbor"), certificate=cached_certificate(harbor), config=config)
    with pytest.raises(ValueError, match="proved_only"):
        ShieldConfig(proved_only=1)


def test_small_loiter_proves_its_tail_on_finer_cells_and_the_cache_keeps_it():
    """harbor's 6 m ``berth-north-tight`` (0.8 m/s, |e| <= 0.01 m/s): at 0.5 m cells only A7 fails (its robust V
    cannot hold the cycle), so the tail proof is tried once more on 0.25 m cells, where it closes; verify re-proves
    it from the manifest's cell size, and the cache (asked for 0.5 m) keeps the certificate."""
    from followset.certificate import certified_cell_sizes
    from followset.trust import cached_trusted
    spec = dict(load_map("harbor").members())["berth-north-tight"]
    cert = cached_certificate(spec)
    tail, vm = cert.manifest["tail"], cert.manifest["viable"]
    assert tail["proved"] is True and vm["cell_size"] == 0.25 and certified_cell_sizes(0.5) == (0.5, 0.25, 0.125)
    R = cert.robust_cells
    assert np.all(R[:, :, 1] - R[:, :, 0] <= 0.25 + 1e-12)
    assert verify_certificate(cert, spec)["tail_proved"] is True
    again = cached_trusted(spec)
    assert again is not None and again.content_digest() == cert.content_digest()


def test_tail_proof_refines_while_only_a7_fails_and_names_every_attempt(monkeypatch):
    """certificate._prove_tail's schedule, with the attempts replaced by a script: while an attempt fails at A7 it
    tries cells TAIL_FINE times finer, TAIL_REFINEMENTS times at most, returns the first attempt that proves, stops
    at a per-cell failure (finer cells cannot help), and a refusal names every attempt's cell size and reason."""
    import followset.certificate as fc
    calls = []

    def script(outcomes):
        def attempt(tp, paving, size, progress, tube):
            calls.append(size)
            stage, V = outcomes[len(calls) - 1]
            return {"tail": {"reason": f"why {size:g}"}, "V": V, "stage": stage, "robust": None}
        return attempt

    class _V:                                            # a proved V small enough for the verifier's flow budget
        cells = np.zeros((1, 2, 2))
        stats = {"horizon": 1.0, "dt": 0.5}

    paving = type("P", (), {"inside": np.array([[[0.0, 1.0], [0.0, 1.0]]]), "field": None, "eps": 0.1})()  # a 1 m box
    cases = [([("A7", None), ("A7", None), ("A7", None)], [0.5, 0.25, 0.125], None),
             ([("A7", None), ("A7", None), ("A7", _V())], [0.5, 0.25, 0.125], 0.125),
             ([("A7", None), ("cells", None)], [0.5, 0.25], None),
             ([("cells", None)], [0.5], None)]
    for outcomes, sizes, proved_at in cases:
        calls.clear()
        monkeypatch.setattr(fc, "_prove_tail_at", script(outcomes))
        out = fc._prove_tail({}, paving, 0.5, False, tube=object())
        assert calls == sizes == [0.5 / fc.TAIL_FINE ** k for k in range(len(sizes))]
        if proved_at is not None:
            assert out["V"] is not None and out["tail"]["reason"] == f"why {proved_at:g}"
        elif len(sizes) > 1:
            assert out["V"] is None and out["tail"]["reason"] == "; ".join(f"at {z:g} m cells: why {z:g}" for z in sizes)
        else:
            assert out["tail"]["reason"] == "why 0.5"            # a per-cell failure: no retry, its own reason
    assert fc.certified_cell_sizes(0.5) == (0.5, 0.25, 0.125)
    # never finer than the paving's eps (the verifier refuses viable.cell_size < eps): at eps 0.2, 0.25 is the last
    calls.clear()
    monkeypatch.setattr(fc, "_prove_tail_at", script([("A7", None)] * 3))
    paving.eps = 0.2
    out = fc._prove_tail({}, paving, 0.5, False, tube=object())
    assert calls == [0.5, 0.25] and out["tail"]["reason"].endswith("at 0.125 m cells: finer than eps = 0.2: not tried")


def test_outer_basin_loiter_proves_its_tail_at_the_second_refinement():
    """harbor's 5 m ``outer-basin-north-cw-tight`` (0.8 m/s, |e| <= 0.01 m/s): its robust V cannot hold the cycle at
    0.5 m nor at 0.25 m cells; on 0.125 m cells (TAIL_REFINEMENTS = 2) it does, and verify re-proves it. The first
    proved backup of the outer basin: its V holds more than half of the outer-basin goal; the shield's default
    (proved members only) then keeps one at every goal of harbor."""
    from followset.certificate import TAIL_FINE, TAIL_REFINEMENTS
    from followset.family import family_coverage
    harbor = load_map("harbor")
    spec = dict(harbor.members())["outer-basin-north-cw-tight"]
    cert = cached_certificate(spec)
    tail, vm = cert.manifest["tail"], cert.manifest["viable"]
    assert TAIL_REFINEMENTS == 2 and tail["proved"] is True and vm["cell_size"] == 0.5 / TAIL_FINE ** 2 == 0.125
    assert np.all(cert.robust_cells[:, :, 1] - cert.robust_cells[:, :, 0] <= 0.125 + 1e-12)
    assert family_coverage([cert.viable_cells], harbor)["goals"]["outer-basin"] > 0.5
    assert verify_certificate(cert, spec)["tail_proved"] is True


def test_islands_goal_loiter_proves_its_tail_at_the_tight_backup():
    """islands' goal loiters (6 m) do not prove their tails at the map's backup (1 m/s, |e| <= 0.03 m/s: A5 fails
    on some cycle cells); their ``-tight`` twins (ISLANDS_TIGHT_BACKUP) do, with V holding much of the goal disc."""
    from followset.family import family_coverage
    from followset.mapspec import ISLANDS_TIGHT_BACKUP
    full = load_map("islands:3")
    members = dict(full.members())
    tight = members["goal-east-tight"]
    assert tight.backup == ISLANDS_TIGHT_BACKUP
    cert = cached_certificate(tight)
    tail = cert.manifest["tail"]
    assert tail["proved"] is True and 0 < tail["zoh_sup"] <= tail["D_max"]
    assert cert.error_set.e_max == ISLANDS_TIGHT_BACKUP.error_radius
    assert family_coverage([cert.viable_cells], full)["goals"]["east"] > 0.5
    loose = cached_certificate(members["goal-east"]).manifest["tail"]
    assert loose["proved"] is False and "ZOH bound" in loose["reason"]


def test_islands_fully_proved_shield_keeps_a_member_per_goal_and_stays_safe():
    """ShieldConfig.proved_only on islands:3: the map's own loiter and the three ``-tight`` goal twins (the
    unproved 1 m/s goal loiters are left out); goal-seeking, random and adversarial episodes have zero violation
    steps, every step is verified, and the goal twins do take over (hand-overs to proved goal members)."""
    from trailer_env import TankTrailerEnv
    from trailer_env.policies import AdversarialPolicy, GoalSeekerPolicy, RandomPolicy
    from trailer_env.shield import FollowSetShield
    env = FollowSetShield(TankTrailerEnv(map="islands:3", action_mode="flat"), config={"proved_only": True})
    assert [m.name for m in env.members] == ["main", "goal-east-tight", "goal-north-tight", "goal-south-tight"]
    used, steps, cost, successes = set(), 0, 0.0, 0
    for pol in (GoalSeekerPolicy(0), RandomPolicy(0), AdversarialPolicy("islands:3", seed=0)):
        for ep in range(6):
            env.reset(seed=200 + ep)
            pol.reset(200 + ep)
            for _ in range(400):
                _, _, term, trunc, info = env.step(pol(env))
                steps += 1
                cost += info["cost"]
                assert info["shield"]["verified"] is True
                used.add(info["shield"]["backup"])
                if term or trunc:
                    break
            successes += bool(isinstance(pol, GoalSeekerPolicy) and info["is_success"])
    assert cost == 0 and steps > 2000
    assert used & {"goal-east-tight", "goal-north-tight", "goal-south-tight"} and successes >= 3


def test_harbor_own_loiter_proves_its_tail_at_the_slower_backup_of_basin_tight():
    """``basin-tight`` drives the streamlines of harbor's own field (same circle, gain and direction) at 0.8 m/s with
    |e| <= 0.02 m/s: its tail is proved (0.5 m cells), the map's own backup's is not."""
    members = dict(load_map("harbor").members())
    own, tight = members["main"].field, members["basin-tight"].field
    assert (tight.center, tight.radius, tight.gain, tight.clockwise) == (own.center, own.radius, own.gain,
                                                                          own.clockwise)
    cert = cached_certificate(members["basin-tight"])
    assert cert.manifest["tail"]["proved"] is True and cert.manifest["viable"]["cell_size"] == 0.5
    assert cert.backup_speed == 0.8 and cert.error_set.e_max == 0.02
    assert cached_certificate(members["main"]).manifest["tail"]["proved"] is False


def test_prove_tail_false_keeps_the_exact_flow_V_and_says_why():
    """``backup.prove_tail: false`` (the permissive twin of a proved member): no tail proof is tried, V is the exact
    flow's viable set (larger than the proved twin's), the reason names the parameter; the key is in the member's
    hash only when false, and a non-boolean is refused naming it."""
    from followset.envelope import Backup
    fam = dict(load_map("paper").members())
    west, tight = fam["west"], fam["west-tight"]
    assert west.backup.prove_tail is False and tight.backup.prove_tail is True
    cert = cached_certificate(west)
    tail = cert.manifest["tail"]
    assert tail["proved"] is False and "prove_tail" in tail["reason"] and tail["checked_cells"] == 0
    assert cert.manifest["viable"]["area"] > 2 * cached_certificate(tight).manifest["viable"]["area"]
    assert verify_certificate(cert, west)["tail_proved"] is False
    assert "prove_tail" not in Backup().to_dict() and Backup(prove_tail=False).to_dict()["prove_tail"] is False
    assert Backup.from_dict(Backup(prove_tail=False).to_dict()) == Backup(prove_tail=False)
    with pytest.raises(ValueError, match="'prove_tail'"):
        Backup(prove_tail=1)


def test_the_finer_attempt_stays_within_the_verifiers_budget(monkeypatch):
    """The second attempt is made only if its cells fit the verifier's budget (MAX_SPLIT_CELLS), else the first
    attempt's record stays, with both reasons: a certificate certify writes always loads."""
    import followset.certificate as C
    spec = dict(load_map("harbor").members())["berth-north-tight"]
    cert = cached_certificate(spec)
    inside = cert.paving.inside
    coarse = C.split_cells_bound(inside, 0.5)
    fine = C.split_cells_bound(inside, 0.25)
    assert fine > 2 * coarse
    monkeypatch.setattr(C, "MAX_SPLIT_CELLS", int((coarse + fine) / 2))
    small = C.certify(spec, progress=False)
    tail = small.manifest["tail"]
    assert tail["proved"] is False and small.manifest["viable"]["cell_size"] == 0.5
    assert "at 0.25 m cells:" in tail["reason"] and "not tried" in tail["reason"]
    assert verify_certificate(small, spec)["valid"]
