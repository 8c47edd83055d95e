"""Pose error metrics on poses with known error, accuracy summaries and the BOP results CSV."""

import numpy as np
import pytest

from synthgen.geometry import rotation_about_axis
from synthgen.pose.metrics import (BOP_RESULTS_HEADER, add, adi, cm_deg_correct, evaluate_poses, mspd, mssd, proj, re,
                              re_te_sym, read_bop_results_csv, silhouette_iou, symmetry_transformations, te,
                              write_bop_results_csv)

K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
R0 = rotation_about_axis([0.2, -0.7, 0.4], 0.9)
T0 = np.array([15.0, -25.0, 650.0])


def box_points(a=40.0, b=30.0, c=20.0, n=7):
    """Grid of points on a centred box: symmetric under 180 deg about every axis."""
    g = np.stack(np.meshgrid(np.linspace(-a, a, n), np.linspace(-b, b, n), np.linspace(-c, c, n), indexing="ij"), -1)
    return g.reshape(-1, 3)


def box_mesh(a=40.0, b=30.0, c=20.0):
    V = np.array([[x, y, z] for x in (-a, a) for y in (-b, b) for z in (-c, c)], float)
    F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return V, F


def asym_points():
    rng = np.random.default_rng(3)
    return rng.uniform([-50, -30, -20], [50, 30, 20], (500, 3))


def test_translation_offset_gives_add_equal_to_offset():
    pts = asym_points()
    d = np.array([3.0, -4.0, 12.0])  # |d| = 13
    assert add(R0, T0 + d, R0, T0, pts) == pytest.approx(13.0, abs=1e-9)
    assert te(T0 + d, T0) == pytest.approx(13.0)
    assert re(R0, R0) == pytest.approx(0.0, abs=1e-9)
    # (3, 1) column translations are accepted too
    assert add(R0, (T0 + d).reshape(3, 1), R0, T0.reshape(3, 1), pts) == pytest.approx(13.0, abs=1e-9)
    assert adi(R0, T0 + d, R0, T0, pts) <= 13.0 + 1e-9


@pytest.mark.parametrize("theta_deg", [1e-6, 0.5, 5.0, 45.0, 90.0, 179.0, 180.0])
def test_rotation_about_axis_gives_re_equal_to_angle(theta_deg):
    dR = rotation_about_axis([1.0, 2.0, -0.5], np.radians(theta_deg))
    assert re(dR @ R0, R0) == pytest.approx(theta_deg, rel=1e-7, abs=1e-9)
    assert re(R0 @ dR, R0) == pytest.approx(theta_deg, rel=1e-7, abs=1e-9)
    assert re(list((dR @ R0).ravel()), R0) == pytest.approx(theta_deg, rel=1e-7, abs=1e-9)


def test_add_s_of_symmetric_object_rotated_by_its_symmetry_is_zero():
    pts = box_points()
    R_sym = rotation_about_axis([0, 0, 1], np.pi)
    R_est = R0 @ R_sym
    assert adi(R_est, T0, R0, T0, pts) == pytest.approx(0.0, abs=1e-9)
    assert add(R_est, T0, R0, T0, pts) > 20.0
    # a real error is still seen by ADD-S
    assert adi(R0, T0 + [0, 0, 5.0], R0, T0, pts) > 1.0


def test_mssd_mspd_with_discrete_symmetry():
    pts = box_points()
    info = {"diameter": 100.0, "symmetries_discrete": [list(np.diag([-1.0, -1.0, 1.0, 1.0]).ravel())]}
    syms = symmetry_transformations(info)
    assert len(syms) == 2 and np.allclose(syms[0]["R"], np.eye(3)) and np.allclose(syms[0]["t"], 0)
    R_est = R0 @ rotation_about_axis([0, 0, 1], np.pi)
    assert mssd(R_est, T0, R0, T0, pts, syms) == pytest.approx(0.0, abs=1e-9)
    assert mspd(R_est, T0, R0, T0, K, pts, syms) == pytest.approx(0.0, abs=1e-7)
    identity_only = syms[:1]
    max_dist = np.linalg.norm(pts[:, :2], axis=1).max() * 2  # 180 deg moves a point by 2 * its radius
    assert mssd(R_est, T0, R0, T0, pts, identity_only) == pytest.approx(max_dist, rel=1e-9)
    assert mspd(R_est, T0, R0, T0, K, pts, identity_only) > 50
    # a translation offset is the max distance for every symmetry
    assert mssd(R0, T0 + [0, 7.0, 0], R0, T0, pts, syms) == pytest.approx(7.0, abs=1e-9)


def test_continuous_symmetry_discretisation_and_mssd():
    info = {"diameter": 100.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    syms = symmetry_transformations(info, max_sym_disc_step=0.01)
    n = int(np.ceil(np.pi / 0.01))
    assert len(syms) == n and np.allclose(syms[0]["R"], np.eye(3))
    assert re(syms[1]["R"], np.eye(3)) == pytest.approx(360.0 / n)
    # combined with one discrete symmetry: every pair
    info2 = dict(info, symmetries_discrete=[list(np.diag([1.0, -1.0, -1.0, 1.0]).ravel())])
    assert len(symmetry_transformations(info2)) == 2 * n
    # an offset axis: the rotation fixes the axis points
    info3 = {"diameter": 100.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [10.0, 5.0, 0]}]}
    for s in symmetry_transformations(info3, 0.5):
        assert np.allclose(s["R"] @ [10.0, 5.0, 3.0] + s["t"], [10.0, 5.0, 3.0])
    # cylinder rotated about its axis by an arbitrary angle: MSSD small, bounded by the discretisation
    ang = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    cyl = np.concatenate([np.stack([50 * np.cos(ang), 50 * np.sin(ang), np.full_like(ang, z)], 1) for z in (-30, 30)])
    R_est = R0 @ rotation_about_axis([0, 0, 1], np.radians(33.3))
    assert mssd(R_est, T0, R0, T0, cyl, syms) < 0.01 * 100.0
    assert add(R_est, T0, R0, T0, cyl) > 25.0


def test_proj_on_known_shift():
    # planar points at constant depth: a lateral shift dx moves every projection by fx * dx / Z
    g = np.stack(np.meshgrid(np.linspace(-30, 30, 5), np.linspace(-30, 30, 5)), -1).reshape(-1, 2)
    pts = np.concatenate([g, np.zeros((len(g), 1))], 1)
    t = np.array([0.0, 0.0, 500.0])
    assert proj(np.eye(3), t + [2.0, 0, 0], np.eye(3), t, K, pts) == pytest.approx(K[0, 0] * 2.0 / 500.0, rel=1e-12)
    assert proj(np.eye(3), t + [0, 3.0, 0], np.eye(3), t, K, pts) == pytest.approx(K[1, 1] * 3.0 / 500.0, rel=1e-12)
    assert mspd(np.eye(3), t + [2.0, 0, 0], np.eye(3), t, K, pts, None) == pytest.approx(K[0, 0] * 2 / 500, rel=1e-12)


def test_cm_deg():
    assert cm_deg_correct(R0, T0 + [0, 0, 49.0], R0, T0)
    assert not cm_deg_correct(R0, T0 + [0, 0, 51.0], R0, T0)
    R_4 = rotation_about_axis([0, 1, 0], np.radians(4.9)) @ R0
    R_6 = rotation_about_axis([0, 1, 0], np.radians(5.1)) @ R0
    assert cm_deg_correct(R_4, T0, R0, T0) and not cm_deg_correct(R_6, T0, R0, T0)
    assert cm_deg_correct(R_6, T0, R0, T0, cm=2, deg=10)


# Symmetries of two builtin objects: eggbox (discrete, 180 deg about z) and bowl (continuous about z),
# plus a discrete one about an axis that misses the origin (so its translation part is not zero).
EGGBOX = {"symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]}
BOWL = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
OFFSET = {"symmetries_discrete": [[-1, 0, 0, 20, 0, -1, 0, -10, 0, 0, 1, 0, 0, 0, 0, 1]]}  # about x=10, y=-5


@pytest.mark.parametrize("info,angle", [(EGGBOX, np.pi), (BOWL, 1.234), (OFFSET, np.pi)])
def test_rotation_and_translation_errors_are_zero_for_a_pose_moved_by_a_symmetry(info, angle):
    syms = symmetry_transformations(info)
    M = np.eye(4)
    if info is BOWL:
        M[:3, :3] = rotation_about_axis([0, 0, 1], angle)  # between two discretisation steps
    else:
        M = np.asarray(info["symmetries_discrete"][0], float).reshape(4, 4)
    R_est, t_est = R0 @ M[:3, :3], R0 @ M[:3, 3] + T0  # the GT pose composed with the symmetry
    assert add(R_est, t_est, R0, T0, box_points()) > 10  # a different pose of the model frame ...
    r, t = re_te_sym(R_est, t_est, R0, T0, syms)  # ... that looks the same
    tol = 0.6 if info is BOWL else 1e-6  # bowl: half a discretisation step (360 / 315 / 2 deg)
    assert r < tol and t < 1e-6
    assert re(R_est, R0) == pytest.approx(np.degrees(angle))
    assert cm_deg_correct(R_est, t_est, R0, T0, syms=syms) and not cm_deg_correct(R_est, t_est, R0, T0)
    # A real error on top of the symmetry is still measured, and no symmetry means the plain errors.
    R_off = R_est @ rotation_about_axis([1, 0, 0], np.radians(7))  # tilts the symmetry axis by 7 deg
    assert re_te_sym(R_off, t_est + [0, 0, 30], R0, T0, syms) == pytest.approx((7.0, 30.0), abs=tol)
    assert re_te_sym(R_est, t_est, R0, T0, None) == pytest.approx((re(R_est, R0), te(t_est, T0)))


def test_evaluate_poses_uses_symmetries_for_re_te_and_5cm5deg():
    syms = symmetry_transformations(EGGBOX)
    flip = rotation_about_axis([0, 0, 1], np.pi)
    recs = [{"scene_id": 0, "im_id": i, "obj_id": 6, "R_est": R0 @ flip, "t_est": T0, "R_gt": R0, "t_gt": T0, "K": K}
            for i in range(3)]
    model = {"pts": box_points(), "diameter": 100.0, "symmetric": True}
    plain = evaluate_poses(recs, {6: model})["overall"]
    assert plain["median_re_deg"] == pytest.approx(180.0) and plain["cm5_deg5"] == 0.0
    aware = evaluate_poses(recs, {6: {**model, "syms": syms}})
    assert aware["overall"]["median_re_deg"] < 1e-6 and aware["overall"]["cm5_deg5"] == 1.0
    assert aware["per_record"][0]["re"] < 1e-6 and aware["overall"]["median_te_mm"] < 1e-9


def test_silhouette_iou_identical_and_disjoint():
    V, F = box_mesh()
    t = np.array([0.0, 0.0, 600.0])
    assert silhouette_iou(V, F, K, R0, t, R0, t, 640, 480) == pytest.approx(1.0)
    assert silhouette_iou(V, F, K, R0, t + [200.0, 0, 0], R0, t, 640, 480) == pytest.approx(0.0)
    half = silhouette_iou(V, F, K, np.eye(3), t + [20.0, 0, 0], np.eye(3), t, 640, 480)
    assert 0.2 < half < 0.9
    assert np.isnan(silhouette_iou(V, F, K, R0, [0, 0, -600.0], R0, [0, 0, -600.0], 640, 480))


def test_evaluate_poses_thresholds_and_summary():
    pts = asym_points()
    V, F = box_mesh()
    models = {
        1: {"pts": pts, "diameter": 100.0, "symmetric": False},
        2: {"pts": box_points(), "diameter": 100.0, "symmetric": True, "vertices": V, "faces": F,
            "width": 640, "height": 480},
    }
    recs = []
    # obj 1: ADD = 4, 9, 14, 20 mm (diameter 100): correct at 0.05 / 0.10 / 0.15 for 1 / 2 / 3 of 4.
    for i, d in enumerate([4.0, 9.0, 14.0, 20.0]):
        recs.append({"scene_id": 0, "im_id": i, "obj_id": 1, "R_est": R0, "t_est": T0 + [d, 0, 0],
                     "R_gt": R0, "t_gt": T0, "K": K, "time": 0.1})
    # obj 2 (symmetric): rotated by its symmetry -> ADD-S 0 -> correct, IoU 1; plus a missed detection.
    recs.append({"scene_id": 0, "im_id": 9, "obj_id": 2, "R_est": R0 @ rotation_about_axis([0, 0, 1], np.pi),
                 "t_est": T0, "R_gt": R0, "t_gt": T0})
    recs.append({"scene_id": 0, "im_id": 10, "obj_id": 2, "R_est": None, "t_est": None, "R_gt": R0, "t_gt": T0})
    out = evaluate_poses(recs, models, K_default=K)
    o1 = out["per_object"][1]
    assert o1["n"] == 4
    assert o1["add_s_0.05"] == pytest.approx(0.25)
    assert o1["add_s_0.10"] == pytest.approx(0.50)
    assert o1["add_s_0.15"] == pytest.approx(0.75)
    assert o1["mean_add_s_mm"] == pytest.approx(np.mean([4, 9, 14, 20]))
    assert o1["median_te_mm"] == pytest.approx(11.5)
    assert o1["median_re_deg"] == pytest.approx(0.0, abs=1e-9)
    assert o1["cm5_deg5"] == 1.0 and o1["mean_time_s"] == pytest.approx(0.1)
    # proj: a lateral shift d at ~650 mm is ~ 0.88 * d px
    shifts = [proj(R0, T0 + [d, 0, 0], R0, T0, K, pts) for d in (4, 9, 14, 20)]
    assert o1["proj_5px"] == pytest.approx(np.mean(np.array(shifts) < 5))
    o2 = out["per_object"][2]
    assert o2["n"] == 2 and o2["n_missing"] == 1
    assert o2["add_s_0.10"] == pytest.approx(0.5) and o2["mean_add_s_mm"] == pytest.approx(0.0, abs=1e-9)
    assert o2["iou_counts"] == {">0.9": 1, ">0.8": 1, ">0.7": 1, "<0.2": 1, "<0.1": 1}
    assert out["overall"]["n"] == 6
    assert out["overall"]["add_s_0.10"] == pytest.approx(3 / 6)
    assert out["object_average"]["add_s_0.10"] == pytest.approx(0.5)
    assert out["object_average"]["n_objects"] == 2
    assert len(out["per_record"]) == 6
    with pytest.raises(KeyError, match="no model"):
        evaluate_poses([dict(recs[0], obj_id=7)], models)


def test_bop_results_csv_round_trip_and_format(tmp_path):
    R1 = rotation_about_axis([1, 1, 0], 0.3)
    recs = [
        {"scene_id": 1, "im_id": 5, "obj_id": 8, "score": 0.75, "R_est": R1, "t_est": np.array([1.5, -2.25, 700.125]),
         "time": 0.0421},
        {"scene_id": 1, "im_id": 6, "obj_id": 9, "R_est": np.eye(3), "t_est": [[0.0], [0.0], [500.0]]},
        {"scene_id": 1, "im_id": 7, "obj_id": 9, "R_est": None, "t_est": None},  # skipped
    ]
    path = write_bop_results_csv(tmp_path / "m_lm-test.csv", recs)
    lines = path.read_text().splitlines()
    assert lines[0] == BOP_RESULTS_HEADER == "scene_id,im_id,obj_id,score,R,t,time"
    assert len(lines) == 3
    fields = lines[1].split(",")
    assert fields[:4] == ["1", "5", "8", "0.75"]
    assert len(fields[4].split(" ")) == 9 and len(fields[5].split(" ")) == 3
    assert fields[5] == "1.5 -2.25 700.125" and fields[6] == "0.0421"
    assert lines[2] == "1,6,9,1.0,1.0 0.0 0.0 0.0 1.0 0.0 0.0 0.0 1.0,0.0 0.0 500.0,-1"
    back = read_bop_results_csv(path)
    assert len(back) == 2
    assert back[0]["scene_id"] == 1 and back[0]["im_id"] == 5 and back[0]["obj_id"] == 8
    assert np.array_equal(back[0]["R_est"], R1) and np.array_equal(back[0]["t_est"], [1.5, -2.25, 700.125])
    assert back[0]["score"] == 0.75 and back[0]["time"] == 0.0421 and back[1]["time"] == -1.0
    # writing what was read gives the same file
    again = write_bop_results_csv(tmp_path / "again.csv", back)
    assert again.read_text() == path.read_text()
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n")
    with pytest.raises(ValueError, match="BOP results"):
        read_bop_results_csv(bad)



def test_mean_pose_is_the_chordal_mean_and_a_rotation():
    from synthgen.pose.metrics import mean_pose

    Rs = [rotation_about_axis([0, 0, 1], np.radians(a)) for a in (-20.0, 0.0, 20.0)]
    R, t = mean_pose(Rs, [[0, 0, 500.0], [0, 0, 700.0], [30.0, 0, 600.0]])
    assert np.allclose(R, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(t, [10.0, 0.0, 600.0])
    R2, _ = mean_pose([rotation_about_axis([1, 0, 0], np.radians(a)) for a in (10.0, 30.0)], [[0, 0, 1]] * 2)
    assert np.allclose(R2, rotation_about_axis([1, 0, 0], np.radians(20.0)), atol=1e-12)
