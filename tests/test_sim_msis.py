"""The MSIS simulator (ulscal.sim.msis): exact geometric truth, the noise model's figures, the
vehicle and its dead reckoning, the files it writes. The figures asserted here are the ones
docs/msis_simulator.md states."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from ulscal.cli.main import main
from ulscal.msis.beams import Beams, split_revolutions
from ulscal.msis.poses import read_poses_csv
from ulscal.msis.rosbag import read_bag, write_bag
from ulscal.optics.water import Water
from ulscal.sim.msis import (
    GRAD16_PER_TURN, MSIS_PRESETS, SCENE_DIR, DeadReckoningNoise, MsisEffects, MsisSimError, SceneFormatError,
    Trajectory,
    ad_interval_units, boundary_profile, dead_reckoning, head_angle_units, load_msis_scene, msis_preset,
    scene_from_dict, simulate_msis, wall_gain,
)

SCENES = ("pool", "harbour", "basin")
PRESETS = ("micron", "ictineu", "miniking")


def effects(**on):
    """Only the named parts of the echo model (the geometric echoes are always there)."""
    return replace(MsisEffects.none(), **on)


def first_bin_above_floor(beams: Beams, floor_count: int = 0):
    """Index of the first bin whose count exceeds the floor, and whether there is one, per beam."""
    above = beams.intensity > floor_count
    has = above.any(axis=1)
    return np.where(has, above.argmax(axis=1), -1), has


def assert_first_returns_exact(res):
    """Simulator truth is exact: in a noise-free recording, for every beam whose true first return
    shows at all (``detectable``: its noise-free echo is at least one count), the first bin above
    the noise floor (count > 0) is bin i with

        |(i + ½)·δr − r_true| ≤ δr/2          (δr = Beams.bin_length_m = c·τ/2)

    (plus 1e-12 m for floating point), and every other beam has no bin above the floor."""
    b = res.beams
    first, has = first_bin_above_floor(b)
    dr = b.bin_length_m
    vis = res.detectable
    assert np.all(np.isfinite(res.range_true_m[vis]))
    err = np.abs((first[vis] + 0.5) * dr[vis] - res.range_true_m[vis])
    assert np.all(has[vis]), f"{np.sum(~has[vis])} beams with a true return show nothing"
    assert np.all(err <= dr[vis] / 2 + 1e-12), f"worst |(i+½)δr − r| = {err.max() / dr[0]:.3f} δr"
    assert not np.any(has[~vis]), f"{np.sum(has[~vis])} beams without a visible true return show an echo"
    # the invisible ones are walls within a few degrees of grazing, and rare
    fin = np.isfinite(res.range_true_m)
    assert np.all(np.degrees(res.incidence_true_rad[fin & ~vis]) > 80.0)
    assert np.sum(fin & ~vis) <= 0.02 * max(1, np.sum(fin))
    return int(vis.sum())


# ----------------------------------------------------------------------------- exact truth
@pytest.mark.parametrize("scene", SCENES)
def test_noise_free_first_return_is_the_geometric_range_for_every_beam(scene):
    sc = load_msis_scene(scene)
    for preset in PRESETS:
        res = simulate_msis(sc, preset, revolutions=1, seed=3, noise_free=True)
        assert len(res.beams) == round(MSIS_PRESETS[preset].beams_per_turn)
        n_vis = assert_first_returns_exact(res)
        # from the harbour's start the Micron's 13.5 m reach few walls, the MiniKing's 30 m not the entrance
        share = {"micron": 0.05, "miniking": 0.6, "ictineu": 0.9}[preset] if scene == "harbour" else 0.9
        assert n_vis >= share * len(res.beams)


def test_noise_free_exact_on_a_moving_vehicle_4_bit_and_tilted():
    res = simulate_msis("harbour", "miniking", revolutions=1, trajectory="lawnmower", speed_m_s=0.5, noise_free=True)
    assert np.ptp(res.x_world_sonar[:, 0]) > 5.0
    assert_first_returns_exact(res)
    res4 = simulate_msis("pool", msis_preset("micron", bits=4), revolutions=0.5, trajectory="line", noise_free=True)
    assert res4.beams.bits == 4 and res4.beams.intensity.max() <= 15
    assert_first_returns_exact(res4)
    tilted = simulate_msis("basin", "micron", revolutions=0.5, tilt_deg=6.0, noise_free=True)
    assert_first_returns_exact(tilted)
    flat = simulate_msis("basin", "micron", revolutions=0.5, noise_free=True)
    ratio = tilted.range_true_m / flat.range_true_m
    np.testing.assert_allclose(ratio, 1.0 / math.cos(math.radians(6.0)), rtol=1e-9)  # slant range of the same wall


def test_truth_follows_the_bearing_convention_of_an_inverted_head():
    """The Micron is mounted inverted: bearing = −head angle. Distances to the square pool's walls
    recomputed here from the bearing (a third, independent formula) match the truth."""
    res = simulate_msis("pool", "micron", revolutions=1, noise_free=True)
    b = res.beams
    np.testing.assert_allclose(b.head_angle_rad, 2 * np.pi * res.head_units / GRAD16_PER_TURN, rtol=0, atol=0)
    assert np.all(res.head_units % MSIS_PRESETS["micron"].step_units == 0)
    np.testing.assert_allclose(np.cos(b.bearing_rad), np.cos(-b.head_angle_rad), atol=1e-12)
    x, y, th = res.x_world_sonar.T
    az = th + b.bearing_rad
    with np.errstate(divide="ignore"):
        tx = np.where(np.cos(az) > 0, 7.5 - x, -7.5 - x) / np.cos(az)
        ty = np.where(np.sin(az) > 0, 7.5 - y, -7.5 - y) / np.sin(az)
    r_pool = np.minimum(np.where(tx > 0, tx, np.inf), np.where(ty > 0, ty, np.inf))
    walls = res.hit_kind == 1
    assert walls.sum() > 350
    np.testing.assert_allclose(res.range_true_m[walls], r_pool[walls], rtol=1e-10)
    beyond = np.isnan(res.range_true_m) & (res.hit_kind == 0)
    assert np.all(r_pool[beyond] >= b.n_bins[0] * b.bin_length_m[0])


def test_bins_follow_the_true_sound_speed_and_the_heads_ad_interval():
    p = MSIS_PRESETS["micron"]
    assert ad_interval_units(13.5, 600) == 47          # 2·13.5/(600·1500) = 30 µs = 46.875 × 640 ns (seed 000)
    assert ad_interval_units(30.0, 200) == 313          # 312.5 rounds half up
    res = simulate_msis("pool", p, revolutions=0.05, noise_free=True)
    tau = 47 * 640e-9
    b = res.beams
    np.testing.assert_allclose(b.ad_interval_s, tau, rtol=1e-15)
    np.testing.assert_allclose(b.bin_length_m, res.sound_speed_m_s * tau / 2, rtol=1e-15)
    assert b.sound_speed_m_s == res.sound_speed_m_s and abs(res.sound_speed_m_s - 1500.0) < 5
    warm = simulate_msis("pool", p, revolutions=0.05, noise_free=True, water=Water(35.0, 0.5, 1.0, acoustic_only=True))
    assert warm.sound_speed_m_s > res.sound_speed_m_s + 20
    assert_first_returns_exact(warm)                    # same walls, other bins: exact at either speed
    assert not np.array_equal(warm.beams.intensity, b.intensity)


# ----------------------------------------------------------------------------- determinism
def test_reproducible_for_a_seed_and_different_for_another():
    a = simulate_msis("basin", "miniking", revolutions=0.5, seed=11, trajectory="line")
    b = simulate_msis("basin", "miniking", revolutions=0.5, seed=11, trajectory="line")
    c = simulate_msis("basin", "miniking", revolutions=0.5, seed=12, trajectory="line")
    assert np.array_equal(a.beams.intensity, b.beams.intensity)
    assert np.array_equal(a.poses_dr.x_world_vehicle, b.poses_dr.x_world_vehicle)
    assert np.array_equal(a.range_true_m, b.range_true_m, equal_nan=True)
    assert np.mean(a.beams.intensity != c.beams.intensity) > 0.5
    assert not np.array_equal(a.poses_dr.x_world_vehicle, c.poses_dr.x_world_vehicle)
    np.testing.assert_array_equal(a.range_true_m, c.range_true_m)          # the truth does not depend on the seed


def test_result_does_not_depend_on_the_memory_budget(monkeypatch):
    import ulscal.sim.msis as sm

    a = simulate_msis("harbour", "ictineu", revolutions=0.5, seed=2)
    monkeypatch.setattr(sm, "MAX_RAYS_X_SEGMENTS", 5000)                    # geometry a few beams at a time
    b = simulate_msis("harbour", "ictineu", revolutions=0.5, seed=2)
    assert np.array_equal(a.beams.intensity, b.beams.intensity)


# ----------------------------------------------------------------------------- noise model figures
def open_scene(**over):
    """A 400 m square container: no wall within any preset's range."""
    d = {"schema": "ulscal.msis_scene/1", "name": "open", "water_depth_m": 40.0,
         "walls": [{"name": "far", "path_m": [[-200, -200], [200, -200], [200, 200], [-200, 200]], "closed": True}],
         "vehicle": {"start_xy_m": [0, 0], "sonar_depth_m": 20.0}}
    d.update(over)
    return scene_from_dict(d, "open-water test scene")


def test_receiver_noise_median_and_spread_follow_the_stated_law():
    """Self-noise only: power exponential with mean N(r) = N10 + 30 log10(r/10) (MiniKing), so the
    median is N(r) + 10 log10(ln 2) = N(r) − 1.59 dB and the dB spread 5.57 dB."""
    p = MSIS_PRESETS["miniking"]
    res = simulate_msis(open_scene(), p, revolutions=1, seed=5, effects=effects(receiver_noise=True))
    db = res.beams.db.astype(float)
    r = res.beams.bin_range_m()[0]
    for r0, want in ((10.0, 21.5 - 1.59), (20.0, 21.5 + 30 * math.log10(2) - 1.59)):
        sl = (r > r0 - 0.5) & (r < r0 + 0.5)
        assert abs(np.median(db[:, sl]) - want) < 0.5, (r0, np.median(db[:, sl]), want)   # counts are 0.31 dB
        assert abs(np.std(db[:, sl]) - 5.45) < 0.3     # 5.57 dB less the clipping of the deepest fades at 0 dB
    assert abs(np.median(db) - 23.6) < 0.5  # the whole open-water recording


def centred_basin(preset, revolutions, eff, seed=0):
    """The basin with the sonar exactly at its centre: every beam meets the wall at normal incidence at 7 m."""
    return simulate_msis("basin", preset, revolutions=revolutions, seed=seed, effects=eff,
                         trajectory=Trajectory.static((-0.3, 0.0, 0.0)))


def test_a_rough_wall_scatters_more_at_oblique_incidence_than_a_smooth_one():
    e = MSIS_PRESETS["micron"].echo
    a = np.radians([0.0, 30.0, 60.0])
    smooth = 10 * np.log10(wall_gain(a, e))
    rough = 10 * np.log10(wall_gain(a, e, [-3.0, -3.0, -3.0]))
    np.testing.assert_allclose(rough, [0.0, 10 * math.log10(10 ** -0.3 * 0.75 + 0.5 * math.exp(-6.25)), -9.0],
                               atol=0.05)
    assert np.all(rough[1:] > smooth[1:] + 5.0)
    np.testing.assert_allclose(wall_gain(a, e, [np.nan] * 3), wall_gain(a, e))    # NaN: the echo model's
    hb = load_msis_scene("harbour")
    assert set(np.unique(hb.seg_diffuse_db).tolist()) == {-6.0, -3.0, -1.0}
    assert np.isnan(load_msis_scene("pool").seg_diffuse_db).all()                  # the paper's mirror-like tiles
    doc = json.loads((SCENE_DIR / "msis_pool.json").read_text())
    doc["walls"][0]["diffuse_db"] = 2.0
    with pytest.raises(SceneFormatError, match="diffuse_db"):
        scene_from_dict(doc)
    doc["walls"][0]["diffuse_db"] = -4.0
    res = simulate_msis(scene_from_dict(doc), "micron", revolutions=1, noise_free=True)
    k = np.flatnonzero(res.detectable & (res.hit_kind == 1))
    want = e.wall_db + 10 * np.log10(wall_gain(res.incidence_true_rad[k], e, -4.0))
    np.testing.assert_allclose(res.echo_db_true[k], want, atol=1e-9)


def test_wall_echo_level_normal_vs_grazing_incidence():
    e = MSIS_PRESETS["micron"].echo
    # the incidence law: specular lobe of 12° + diffuse −15 dB · cos²α
    g = 10 * np.log10(wall_gain(np.radians([0.0, 10.0, 30.0, 60.0, 80.0]), e))
    np.testing.assert_allclose(g, [0.0, -2.9, -15.9, -21.0, -30.2], atol=0.05)
    # noise-free (pencil) recordings carry exactly that level at the first return
    res = simulate_msis("pool", "micron", revolutions=1, noise_free=True)
    first, has = first_bin_above_floor(res.beams)
    k = np.flatnonzero(res.detectable & (res.hit_kind == 1))
    got = res.beams.db[k, first[k]]
    want = e.wall_db + 10 * np.log10(wall_gain(res.incidence_true_rad[k], e))
    assert np.all(np.abs(got - want) <= 0.5 * 80 / 255 + 1e-6)
    # full model, a whole recording: peaks at normal incidence ≈ 39.5 dB, oblique walls below seed 000's 22 dB
    full = simulate_msis("pool", "micron", revolutions=1, seed=1)
    db = full.beams.db.astype(float)
    dr = full.beams.bin_length_m[0]
    inc = np.degrees(full.incidence_true_rad)

    def peak(mask):
        out = []
        for kk in np.flatnonzero(mask & (full.hit_kind == 1)):
            i0 = int(full.range_true_m[kk] / dr)
            out.append(db[kk, max(i0 - 2, 0): i0 + int(0.5 / dr)].max())
        return np.median(out)
    assert abs(peak(inc < 5) - 39.5) < 1.5
    assert abs(peak((inc > 25) & (inc < 35)) - 25.0) < 2.0
    assert peak((inc > 55) & (inc < 65)) < 22.0
    assert peak(inc < 5) - peak((inc > 55) & (inc < 65)) > 15.0
    # deterministic whole-beam echo of a wall at normal incidence (the vertical beam meets it obliquely)
    det = centred_basin("micron", 0.1, effects(beam_footprint=True))
    assert abs(np.median(det.beams.db.max(axis=1)) - 36.7) < 0.2


def test_miniking_recording_matches_the_real_bags_figures():
    """Real MiniKing bags: median ≈ 26 dB, wall peaks 38–45 dB (../shared/data/real/msis_miniking)."""
    res = simulate_msis("basin", "miniking", revolutions=1, seed=1)
    db = res.beams.db.astype(float)
    assert abs(np.median(db) - 26.0) < 1.0
    dr = res.beams.bin_length_m[0]
    peaks = [db[k, int(res.range_true_m[k] / dr) - 2: int(res.range_true_m[k] / dr) + 4].max()
             for k in np.flatnonzero(res.hit_kind == 1)]
    p10, p50, p90 = np.percentile(peaks, [10, 50, 90])
    assert 35.0 < p10 < 37.5 and 39.5 < p50 < 42.0 and 43.5 < p90 < 46.0     # 10 seeds: 36.1, 40.6, 44.7


@pytest.mark.parametrize("preset, scene", [("miniking", "basin"), ("micron", "basin")])
def test_ringing_extent(preset, scene):
    """Ringing ``ringing_db (1 − r/ringing_m)``: the median over a recording stays ≥ 3 dB out to
    ≈ ringing_m (Micron 2.0 m, seed 000 §2.1; MiniKing 0.6 m, as in the real bags)."""
    res = simulate_msis(scene, preset, revolutions=1, seed=2)
    e = res.preset.echo
    med = np.median(res.beams.db, axis=0)
    dr = res.beams.bin_length_m[0]
    i_quiet = int(np.argmax(med < 3.0))
    extent = i_quiet * dr
    assert e.ringing_m * (1 - 3 / e.ringing_db) - dr <= extent <= e.ringing_m + dr
    assert med[0] > e.ringing_db - 6


def test_speckle_is_exponential_in_power():
    """Echoes carry multiplicative Gamma(k = 1) speckle: across beams seeing the same wall at the
    same range, the bin power has a coefficient of variation 1/√k = 1."""
    res = centred_basin("miniking", 2, effects(beam_footprint=True, speckle=True), seed=4)
    P = 10 ** (res.beams.db.astype(float) / 10)
    det = centred_basin("miniking", 0.05, effects(beam_footprint=True))
    lvl = det.beams.db[0].astype(float)
    cols = np.flatnonzero((lvl > 20) & (lvl < 50))
    assert cols.size >= 2 and np.ptp(det.beams.db[:, cols].astype(float), axis=0).max() <= 1.0
    cv = P[:, cols].std(axis=0) / P[:, cols].mean(axis=0)
    assert np.all(np.abs(cv - 1.0) < 0.15), cv
    assert abs(np.mean(P[:, cols], axis=0) / 10 ** (lvl[cols] / 10) - 1).max() < 0.15  # mean 1


def test_surface_ring_and_multiples():
    e = MSIS_PRESETS["micron"].echo
    res = simulate_msis("basin", "micron", revolutions=0.25, effects=effects(beam_footprint=True, surface=True))
    med = np.median(res.beams.db.astype(float), axis=0)
    r = res.beams.bin_range_m()[0]
    prof = boundary_profile(r, -1.2, 0.0, math.radians(35.0))    # the surface 1.2 m above the sonar
    r_star = r[np.argmax(prof)]
    assert abs(r_star - 4.72) < 0.03                                # the ring: 1.2 m / sin 14.7° ≈ 4.72 m
    with np.errstate(divide="ignore"):
        want = e.surface_db + 10 * np.log10(prof)
    near = (want > e.surface_db - 10) & (r < 5.5)                   # in front of the basin wall
    assert np.all(np.abs(med[near] - want[near]) <= 0.5 * 80 / 255 + 1e-6)
    assert abs(med[r < 5.5].max() - e.surface_db) < 0.2
    m = centred_basin("miniking", 0.05, effects(beam_footprint=True, multiples=True))
    db = m.beams.db[0].astype(float)
    rr = m.beams.bin_range_m()[0]
    first = db[(rr > 6.5) & (rr < 8)].max()
    double = db[(rr > 13.5) & (rr < 15.5)].max()
    triple = db[(rr > 20.5) & (rr < 23)].max()
    loss = MSIS_PRESETS["miniking"].echo.multiple_loss_db           # 8 dB a further round trip
    assert abs((first - double) - loss) < 0.6 and abs((double - triple) - loss) < 0.6


def test_aeration_bursts_are_near_the_head_and_occasional():
    p = msis_preset("miniking", echo={"aeration_per_turn": 4.0})
    res = simulate_msis(open_scene(), p, revolutions=3, seed=9, effects=effects(aeration=True))
    hit = res.beams.intensity > 0
    rows = hit.any(axis=1)
    r = res.beams.bin_range_m()[0]
    assert 0.01 < rows.mean() < 0.3
    assert not hit[:, r > 5.0 + 2.5 / 2 + res.beams.bin_length_m[0]].any()   # centre ≤ 5 m, width ≤ 2.5 m
    lvl = res.beams.db[hit]
    assert abs(np.median(lvl) - p.echo.aeration_db) < 4.0


# ----------------------------------------------------------------------------- vehicle and dead reckoning
def test_moving_vehicle_truth_poses_follow_the_trajectory():
    sc = load_msis_scene("pool")
    res = simulate_msis(sc, "miniking", revolutions=1, trajectory="line", speed_m_s=0.3)
    t = res.beams.time_s - res.beams.time_s[0]
    x0, y0, th0 = sc.start_x_world_vehicle
    want = np.column_stack([x0 + 0.3 * t * np.cos(th0), y0 + 0.3 * t * np.sin(th0)])
    np.testing.assert_allclose(res.poses_true.x_world_vehicle[:, :2], want, atol=1e-12)
    np.testing.assert_allclose(res.poses_true.time_s, res.beams.time_s)
    m = sc.x_vehicle_sonar
    want_s = want + m[0] * np.array([np.cos(th0), np.sin(th0)])  # mounted m[0] ahead, m[1] = 0, m[2] = 0
    np.testing.assert_allclose(res.x_world_sonar[:, :2], want_s, atol=1e-12)
    # the lawnmower: 3 legs joined by two opposite half turns end one leg ahead, two spacings to starboard
    traj = Trajectory.lawnmower((1.0, 2.0, 0.5), 0.25, leg_m=6.0, spacing_m=2.0, legs=3)
    end = traj.pose_at(np.array([1e4]))[0]
    c, s = math.cos(0.5), math.sin(0.5)
    np.testing.assert_allclose(end, [1 + 6 * c - 4 * s, 2 + 6 * s + 4 * c, 0.5], atol=1e-9)
    tt = np.linspace(0, traj.length_m / 0.25, 2001)
    p = traj.pose_at(tt)
    step = np.hypot(*np.diff(p[:, :2], axis=0).T)
    assert np.all(step <= 0.25 * np.diff(tt) + 1e-12) and np.all(step > 0.25 * np.diff(tt) * 0.999)
    mid = traj.pose_at(np.array([(6 + math.pi / 2) / 0.25]))[0]   # half way round the first turn: heading +90°
    np.testing.assert_allclose(mid[2], 0.5 + math.pi / 2, atol=1e-12)


def test_a_trajectory_through_a_wall_is_refused():
    with pytest.raises(MsisSimError, match="crosses the wall 'pool'"):
        simulate_msis("pool", "micron", revolutions=2, trajectory="line", speed_m_s=0.5, noise_free=True)
    with pytest.raises(MsisSimError, match="inside the solid wall 'caisson'"):
        simulate_msis("harbour", "miniking", revolutions=0.1, trajectory=Trajectory.static((12.0, -18.0, 0.0)))


def test_dead_reckoning_drifts_by_the_stated_amount():
    noise = DeadReckoningNoise()
    traj = Trajectory.line((0.0, 0.0, 0.3), 0.5)
    T = 600.0
    pred = noise.predicted_drift_m(0.5, T)
    assert abs(pred - 4.22) < 0.01                      # 1° compass bias and (4, −3) mm/s DVL bias at 0.5 m/s
    sig = noise.random_walk_sigma_m(T)
    errs = []
    for seed in range(6):
        poses, log = dead_reckoning(traj, 0.0, T, noise, np.random.default_rng(seed))
        truth = traj.pose_at(poses.time_s)
        errs.append(np.hypot(*(poses.x_world_vehicle[-1, :2] - truth[-1, :2])))
        assert abs(np.degrees(np.median(poses.x_world_vehicle[:, 2] - truth[:, 2])) - 1.0) < 0.05
    assert abs(np.mean(errs) - pred) < 3 * sig
    # inside a simulation: the DR covers every ping and drifts; noise-free it is the truth
    res = simulate_msis("harbour", "ictineu", revolutions=1, trajectory="lawnmower", seed=3)
    assert res.poses_dr.covers(res.beams.time_s)
    assert abs(1.0 / np.median(np.diff(res.poses_dr.time_s)) - 5.0) < 1e-5
    e = np.hypot(*(res.poses_dr.at(res.beams.time_s)[:, :2] - res.poses_true.x_world_vehicle[:, :2]).T)
    assert e[-1] > 0.01
    nf = simulate_msis("harbour", "ictineu", revolutions=1, trajectory="lawnmower", noise_free=True)
    e = np.hypot(*(nf.poses_dr.at(nf.beams.time_s)[:, :2] - nf.poses_true.x_world_vehicle[:, :2]).T)
    assert e.max() < 1e-3


# ----------------------------------------------------------------------------- scan modes
def test_sector_scan_ping_pongs_between_its_limits():
    u = head_angle_units(25, 16, mode="sector", sector_units=(6300, 100))
    assert u[0] == 6300 and set(np.unique(u).tolist()) == {(6300 + 16 * k) % 6400 for k in range(13)}
    np.testing.assert_array_equal(u[:15], [(6300 + 16 * k) % 6400 for k in [*range(13), 11, 10]])
    p = msis_preset("micron", mode="sector", sector_units=(5600, 800))
    res = simulate_msis("pool", p, revolutions=4, noise_free=True)
    revs = split_revolutions(res.beams)
    assert revs.mode == "sector" and len(revs) == 4
    assert_first_returns_exact(res)


# ----------------------------------------------------------------------------- scenes
def test_scene_truth_corners_and_segments():
    pool = load_msis_scene("pool")
    assert pool.n_segments == 4 and len(pool.corners) == 4
    assert all(c.angle_deg == 90.0 and c.kind == "concave" for c in pool.corners)
    for c in pool.corners:                                 # the wall directions point along the walls
        assert abs(abs(c.d1_world[0]) + abs(c.d1_world[1]) - 1) < 1e-12
    harbour = load_msis_scene("harbour")
    ang = np.array([c.angle_deg for c in harbour.corners])
    assert np.sum((ang >= 70) & (ang <= 120)) >= 15 and np.sum((ang < 70) | (ang > 120)) >= 3
    assert {c.kind for c in harbour.corners} == {"concave", "convex"}
    assert any(a["kind"] == "arc" and a["radius_m"] == 14.0 for a in harbour.arcs)
    basin = load_msis_scene("basin")
    r = np.hypot(*basin.seg_p0_world_m.T)
    np.testing.assert_allclose(r, 7.0, rtol=1e-12)
    assert len(basin.corners) == 0 and basin.arcs[0]["max_sagitta_m"] <= 0.001
    # water-side normals point into the water: toward the pool's centre
    mid = 0.5 * (pool.seg_p0_world_m + pool.seg_p1_world_m)
    assert np.all(np.sum(pool.seg_n_water_world * -mid, axis=1) > 0)
    json.dumps(harbour.truth_dict())


@pytest.mark.parametrize("change, key", [
    (lambda d: d.pop("water_depth_m"), "water_depth_m"),
    (lambda d: d["walls"][0].update(path_m=[[0, 0], "x"]), "walls[0].path_m[1]"),
    (lambda d: d["walls"][0].update(z_botom_m=3), "walls[0]"),
    (lambda d: d["walls"][0].update(closed=False) or d["walls"][0].pop("solid"), "walls[0].water_side"),
    (lambda d: d["targets"].append({"xy_m": [0, 0]}), "targets[2].strength_db"),
    (lambda d: d["vehicle"].update(sonar_depth_m=9.0), "vehicle.sonar_depth_m"),
    (lambda d: d.update(schema="ulscal.jig/1"), "schema"),
])
def test_bad_scene_json_names_the_file_and_key(tmp_path, change, key):
    d = json.loads((SCENE_DIR / "msis_pool.json").read_text())
    change(d)
    p = tmp_path / "bad_scene.json"
    p.write_text(json.dumps(d))
    with pytest.raises(SceneFormatError) as e:
        load_msis_scene(p)
    assert str(p) in str(e.value) and key in str(e.value)


def test_unknown_scene_or_preset():
    with pytest.raises(SceneFormatError, match="built-in scenes are basin, harbour, pool"):
        load_msis_scene("lake")
    with pytest.raises(MsisSimError, match="presets: micron, ictineu, miniking"):
        msis_preset("seaking")


# ----------------------------------------------------------------------------- files
@pytest.mark.parametrize("preset", ["miniking", "micron"])
def test_bag_reads_back_to_the_same_beams(tmp_path, preset):
    res = simulate_msis("basin", preset, revolutions=0.1, seed=1)
    b = res.beams
    p = write_bag(tmp_path / "b.bag", b, layout=res.preset.bag_layout)
    back = read_bag(p, mounting=res.preset.mounting)
    assert len(back) == len(b)
    np.testing.assert_array_equal(back.intensity, b.intensity)
    np.testing.assert_array_equal(back.n_bins, b.n_bins)
    np.testing.assert_allclose(back.time_s, b.time_s, rtol=0, atol=1e-6)
    np.testing.assert_allclose(back.head_angle_rad, b.head_angle_rad, rtol=0, atol=1e-6)
    units = np.round(back.head_angle_rad * GRAD16_PER_TURN / (2 * np.pi)).astype(int) % GRAD16_PER_TURN
    np.testing.assert_array_equal(units, res.head_units)  # the 1/16-gradian angles survive float32 degrees
    np.testing.assert_allclose(back.bin_length_m, b.bin_length_m, rtol=1e-6)
    np.testing.assert_allclose(back.range_m, b.range_m, rtol=1e-6)
    np.testing.assert_allclose(back.bearing_rad, b.bearing_rad, atol=1e-6)
    assert back.bits == b.bits and back.info.mounting == b.info.mounting


def test_cli_writes_the_data_set_and_refuses_a_non_empty_folder(tmp_path, capsys):
    out = tmp_path / "sim"
    argv = ["sim", "msis", "--scene", "basin", "--preset", "miniking", "--revolutions", "0.25",
            "--trajectory", "lawnmower", "--seed", "4", "--out", str(out)]
    assert main(argv) == 0
    assert "wrote 100 beams" in capsys.readouterr().out
    for f in ("beams.bag", "beams.npz", "truth.json", "truth.npz", "poses_true.csv", "poses_dr.csv"):
        assert (out / f).is_file()
    beams = Beams.load(out / "beams.npz")
    truth = json.loads((out / "truth.json").read_text())
    assert truth["schema"] == "ulscal.simmsis/1" and truth["seed"] == 4 and truth["trajectory"]["kind"] == "lawnmower"
    assert truth["scene"]["name"] == "msis_basin" and truth["beams"]["n"] == 100
    assert truth["water"]["sound_speed_m_s"] == beams.sound_speed_m_s
    arrays = np.load(out / "truth.npz")
    assert arrays["range_true_m"].shape == (100,) and arrays["x_world_sonar"].shape == (100, 3)
    assert arrays["dvl_u_m_s"].shape == arrays["dvl_time_s"].shape == (len(read_poses_csv(out / "poses_dr.csv")),)
    bag = read_bag(out / "beams.bag")
    np.testing.assert_array_equal(bag.intensity, beams.intensity)
    assert bag.sound_speed_m_s == 1500.0                  # a driver's bag: bins at the nominal speed …
    np.testing.assert_allclose(bag.with_sound_speed(truth["water"]["sound_speed_m_s"]).bin_length_m,
                               beams.bin_length_m, rtol=1e-6)          # … exact once re-ranged
    pt, pd = read_poses_csv(out / "poses_true.csv"), read_poses_csv(out / "poses_dr.csv")
    np.testing.assert_allclose(pt.time_s, beams.time_s, atol=1e-6)
    assert pd.covers(beams.time_s)
    assert main(argv) == 2
    assert "not empty" in capsys.readouterr().err
    assert main([*argv, "--force", "--seed", "5"]) == 0
    assert json.loads((out / "truth.json").read_text())["seed"] == 5
    assert main(["sim", "msis", "--scene", str(tmp_path / "none.json"), "--out", str(tmp_path / "x")]) == 2


def test_extra_outputs_plug_into_the_writer(tmp_path):
    """The hook for more formats of a recording (e.g. a SeaNet byte stream)."""
    from ulscal.sim.msis import write_msis_dataset

    res = simulate_msis("basin", "miniking", revolutions=0.05, noise_free=True)
    seen = {}

    def write_units(result, path):
        seen["units"] = result.head_units
        path.write_text(" ".join(map(str, result.head_units)))

    paths = write_msis_dataset(res, tmp_path / "d", extra_writers={"head_units.txt": write_units})
    assert paths["head_units.txt"].read_text().split()[:3] == ["0", "16", "32"]
    assert json.loads(paths["truth.json"].read_text())["files"]["head_units.txt"] == "head_units.txt"
