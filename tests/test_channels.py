"""Channels, not slots: any bodies and named scalar channels, selected by body and kind; JIGSAWS is the layout of
its four manipulators, its feature sets unchanged; the six-sensor twin (conf/data/sensors.yaml) read, trained,
swept over its own folds, annotated and streamed."""

import json

import numpy as np
import pytest
import torch

import surgformer.run as training
from surgformer.config import run_cli
from surgformer.data.channels import DA_VINCI, JIGSAWS, Inputs, Layout
from surgformer.data.schema import DataError
from surgformer.data.synthetic import write_synthetic
from surgformer.data.table import load_table
from surgformer.data.table_map import table_config
from surgformer.data.write import SENSORS, sensor_name, write_sensor_folds, write_sensors
from surgformer.files import CONF
from surgformer.regimes import make_module
from tests.conftest import compose_cfg

SENSORS_MAP = table_config(str(CONF / "data" / "sensors.yaml"))
USERS = "BCDE"


def _twin(d, users: str, trials: int, seconds: float, folds: int):
    """The six-sensor twin of a synthetic Suturing (its trials and the recordings folder)."""
    from surgformer.data.jigsaws import load_task

    write_synthetic(d / "jigsaws", seed=0, task="Suturing", users=users, trials_per_user=trials, max_seconds=seconds)
    data = load_task(d / "jigsaws", "Suturing", use_cache=False)
    for i, t in enumerate(data.trials):
        write_sensors(t, d / "rec", users, seed=i)
    write_sensor_folds(d / "rec", users, k=folds)
    return d / "rec", data


@pytest.fixture(scope="module")
def twin(tmp_path_factory):
    """4 participants x 2 recordings of 40 s, and 2 fold lists."""
    return _twin(tmp_path_factory.mktemp("sensors"), USERS, 2, 40.0, 2)


def test_the_jigsaws_layout_gives_the_feature_sets_of_before_to_the_column():
    """group, dipietro and both of either arm: the columns the 76-column formula gave (38 a group, 19 a
    manipulator; pos 0-2, rot 3-11, vel 12-14, angvel 15-17, grip 18), in its order."""
    fields = {"pos": range(3), "rot": range(3, 12), "vel": range(12, 15), "angvel": range(15, 18), "grip": [18]}
    sets = {"group": list(fields), "dipietro": ["pos", "vel", "grip"]}
    for arm, groups in (("mtm", [0]), ("psm", [1])):
        for name, kinds in sets.items():
            want = [38 * g + 19 * m + c for g in groups for m in (0, 1) for f in kinds for c in fields[f]]
            assert Inputs(JIGSAWS, arm, name).columns == want
        assert Inputs(JIGSAWS, arm, "both").columns == list(range(76))
        assert Inputs(JIGSAWS, arm).position_columns == [38 * groups[0] + c for c in (0, 1, 2, 19, 20, 21)]
    assert JIGSAWS.width == 76 and JIGSAWS.name(38) == "psm_left_x" and JIGSAWS.name(75) == "psm_right_grip"


def test_bodies_kinds_and_channels_are_selected_by_name_and_every_mistake_is_named():
    lay = Layout(SENSORS, ("wrist_gap",))
    assert lay.width == 6 * 19 + 1 and not lay.da_vinci
    every = Inputs(lay)
    assert every.read_bodies == list(SENSORS) and every.width == 6 * 19 + 1  # group: every kind, every channel
    assert every.tracked == ["left_wrist", "left_thumb"]  # null: the first two bodies read
    index = Inputs(lay, features=["pos", "vel", "wrist_gap"], bodies=["*_index"], track=["left_index", "right_index"])
    assert index.names() == [f"{s}_index_{c}" for s in ("left", "right") for c in ("x", "y", "z", "vx", "vy", "vz")] \
        + ["wrist_gap"]
    assert index.position_columns == [lay.column(b, "pos", i) for b in ("left_index", "right_index") for i in range(3)]
    assert str(index) == "left_index, right_index + wrist_gap: 13 features"
    for kw, msg in [({"bodies": ["*_elbow"]}, "'\\*_elbow' matches no body"),
                    ({"features": ["pos", "force"]}, "'force' is neither a kind"),
                    ({"features": "everything"}, "must be one of group, dipietro, both"),
                    ({"track": ["left_index"]}, "data.track must name two bodies"),
                    ({"track": ["left_index", "right_elbow"]}, "data.track must name two bodies"),
                    ({"bodies": "left_index"}, "data.bodies must be a list")]:
        with pytest.raises(DataError, match=msg):
            Inputs(lay, **kw)
    # a table of da Vinci manipulators keeps the 76 columns; reading one it does not map is refused by name
    psm = Layout(DA_VINCI, (), ("mtm_left", "mtm_right"))
    assert Inputs(psm, "psm").columns == list(range(38, 76))
    with pytest.raises(DataError, match="data.arm=mtm .* maps psm_left, psm_right \\(no mtm_left, mtm_right\\)"):
        Inputs(psm, "mtm")
    with pytest.raises(DataError, match="data.track must name two bodies"):
        Inputs(psm, "psm", track=["mtm_left", "psm_right"])  # a body the map leaves out has no position


def test_the_twin_reads_as_six_bodies_with_its_euler_angles_as_the_rotations_written(twin):
    rec, data = twin
    tasks = load_table(rec, "Sensors", SENSORS_MAP, use_cache=False)
    assert tasks.layout == Layout(SENSORS, ("wrist_gap",)) and len(tasks.trials) == len(data.trials)
    assert tasks.users == ["P001", "P002", "P003", "P004"]
    src = data.trials[0]  # Suturing_B001: P001_tissue1, the same 30 Hz frames
    got = next(t for t in tasks.trials if t.name == sensor_name(src, USERS))
    assert got.name == "P001_tissue1" and got.fields == {"condition": "tissue"} and got.number == 1
    assert tasks.class_names[:3] == ["idle", "reach", "position"]
    assert not [i for i in tasks.issues if i.action != "note"]  # wrapped Euler angles: no rotation jump
    lay = tasks.layout
    for body, psm in (("left_index", 38), ("right_index", 57)):
        c = lay.column(body, "pos")
        np.testing.assert_allclose(got.kinematics[:, c:c + 3], src.kinematics[:, psm:psm + 3], atol=1e-6)
        np.testing.assert_allclose(got.kinematics[:, c + 3:c + 12], src.kinematics[:, psm + 3:psm + 12], atol=1e-5)
    # what `-m sweep=folds` and `-m sweep=louo cv.by=condition` sweep over on it
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        sweeps = [compose("train", overrides=["data=sensors", f"data.root={rec}", *o], return_hydra_config=True)
                  for o in (["cv=files", f"cv.dir={rec / 'folds'}", "sweep=folds"], ["sweep=louo", "cv.by=condition"])]
    assert [OmegaConf.to_container(c.hydra.sweeper.params, resolve=True) for c in sweeps] == [
        {"cv.fold": "1,2"}, {"cv.fold": "balloon,tissue"}]
    # labels: frame numbers from 0, ends included, `idle` the background: the frames' own gestures, renumbered
    ids = {0: 0, **{g: k + 1 for k, g in enumerate((1, 2, 3, 4, 5, 6, 8, 9, 10, 11))}}
    assert np.array_equal(got.labels, np.vectorize(ids.get)(src.labels))


def test_each_bodys_channels_reach_the_network_and_only_the_bodies_read(twin):
    """A changed reading of one sensor changes the normalised network input exactly in that sensor's features;
    a model of the wrists alone does not see it."""
    lay = Layout(SENSORS, ("wrist_gap",))
    frame = torch.randn(lay.width, dtype=torch.float64).float()
    for bodies in (None, ["left_wrist", "right_wrist"]):
        inp = Inputs(lay, bodies=bodies)
        m = make_module("gesture_recog", model={"name": "mstcn"}, n_feat=inp.width, table=SENSORS_MAP,
                        bodies=bodies)
        assert m.inputs == inp
        for body in SENSORS:
            moved = frame.clone()
            c = lay.column(body, "rot", 4)
            moved[c] += 0.5
            k0, k1 = m.normalise_frame(frame)[0], m.normalise_frame(moved)[0]
            changed = torch.nonzero(k0 != k1).flatten().tolist()
            assert changed == ([inp.columns.index(c)] if body in inp.read_bodies else []), (bodies, body)
        moved = frame.clone()
        moved[-1] += 1.0  # the channel: read by both (group reads every channel)
        assert (m.normalise_frame(frame)[0] != m.normalise_frame(moved)[0]).sum() == 1
    # the export's contract names the layout's columns: a program without surgformer builds the frame from it
    from surgformer import export

    c = export.contract(m, [], [], "window")
    assert c["width"] == lay.width and c["layout"]["bodies"] == list(SENSORS)
    assert [f["name"] for f in c["feature_columns"]][:3] == ["left_wrist_x", "left_wrist_y", "left_wrist_z"]
    assert c["feature_columns"][-1]["name"] == "wrist_gap" and c["gesture_names"][:2] == ["idle", "reach"]


@pytest.mark.slow
def test_the_twin_trains_sweeps_its_folds_annotates_and_streams(twin, tmp_path):
    """End to end on the six-sensor twin: a LOUO run and the dataset's fold files as a sweep, annotate in the
    recording's own frame numbers with its own label names, and the stream of a recording."""
    rec, _ = twin
    common = ["data=sensors", f"data.root={rec}", "trainer.max_epochs=2", "trainer.enable_progress_bar=false",
              "model.stages=1", "model.layers=4", "logger=none"]
    # the LOUO run reads its vocabulary from the label tables (gestures=auto): the names travel with the checkpoint
    training.train(compose_cfg(*common, "cv.fold=P002", "data.table.gestures=auto", output_dir=tmp_path / "louo"))
    m = json.loads((tmp_path / "louo" / "metrics.json").read_text())
    names = ["idle", *sorted(SENSORS_MAP["gestures"])]
    assert m["gesture_names"] == names and "test/trial/online/frame_acc_no_bg" in m["metrics"]
    from surgformer.checkpoints import load_module

    assert load_module(tmp_path / "louo" / "checkpoints" / "last.ckpt").class_names == names
    for fold in ("1", "2"):  # sweep=folds runs these (2 folds of 2 participants); each job is one of them
        training.train(compose_cfg(*common, "cv=files", f"cv.dir={rec / 'folds'}", f"cv.fold={fold}",
                                   output_dir=tmp_path / f"fold{fold}"))
        split = json.loads((tmp_path / f"fold{fold}" / "metrics.json").read_text())["split"]
        assert ("P001_" in split and "P003_" in split) == (fold == "1") and ("P002_" in split) == (fold == "2")
    from surgformer import stream
    from surgformer.annotate import main as annotate

    assert run_cli(annotate, ["--ckpt", str(tmp_path / "louo"), "--input", str(rec / "P002_tissue1.csv"),
                              "--out", str(tmp_path / "ann")]) == 0
    header = (tmp_path / "ann" / "P002_tissue1.posteriors.csv").read_text().splitlines()[0].split(",")
    assert header[:3] == ["frame", "time_s", "idle"] and set(header[2:]) <= set(names) and "G7" not in header
    from surgformer.data.table_map import layout

    auto_map = tmp_path / "auto.yaml"  # a map of gestures=auto given to annotate: the model's names, in its order
    auto_map.write_text(json.dumps({"table": {**SENSORS_MAP, "gestures": "auto"}}))
    assert layout(str(auto_map), [load_module(tmp_path / "louo" / "checkpoints" / "last.ckpt")]).names() == names
    ckpt = tmp_path / "louo" / "checkpoints" / "last.ckpt"
    out = tmp_path / "stream.csv"
    assert run_cli(stream.main, ["--ckpt", str(ckpt), "--replay", str(rec / "P002_tissue1.csv"), "--out",
                                 str(out)]) == 0
    rows = out.read_text().splitlines()
    assert len(rows) > 100 and rows[-1].split(",")[2].split()[0] in SENSORS_MAP["gestures"] + ["idle"]


@pytest.mark.slow
def test_a_recogniser_of_every_sensor_beats_one_of_the_wrists_alone(tmp_path):
    """The twin's instruments are on the index and thumb sensors, the wrists only drift with the hands: if the
    other bodies' channels did not reach the model, the two would score alike (measured: 0.65 against 0.27 with
    these settings, 0.75 against 0.25 with twice the epochs; the training users' majority is about 0.27)."""
    rec, _ = _twin(tmp_path, "BCDEFG", 3, 90.0, 3)  # 6 participants x 3 recordings of 90 s
    common = ["data=sensors", f"data.root={rec}", "cv.fold=P002", "trainer.max_epochs=10", "model.stages=1",
              "model.layers=4", "trainer.enable_progress_bar=false", "logger=none"]
    acc = {}
    for name, bodies in (("every", []), ("wrists", ["data.bodies=[left_wrist,right_wrist]"])):
        training.train(compose_cfg(*common, *bodies, output_dir=tmp_path / name))
        rec_ = json.loads((tmp_path / name / "metrics.json").read_text())
        acc[name] = rec_["metrics"]["test/acc"]
        assert rec_["inputs"].startswith("left_wrist, " + ("left_thumb" if name == "every" else "right_wrist"))
    assert acc["every"] > acc["wrists"] + 0.2, acc


def test_gestures_auto_reads_the_vocabulary_from_the_label_tables(twin, tmp_path):
    """data.table.gestures=auto: the labels the tables name, the background aside, in natural order; every frame
    the class of its own label, as with the list given."""
    from surgformer.data.labels import vocabulary
    from surgformer.data.table_map import TableSpec

    rec, _ = twin
    given = load_table(rec, "Sensors", SENSORS_MAP, use_cache=False)
    auto = load_table(rec, "Sensors", {**SENSORS_MAP, "gestures": "auto"}, use_cache=False)
    assert auto.class_names == ["idle", *sorted(SENSORS_MAP["gestures"])]
    for a, g in zip(auto.trials, given.trials):
        assert [auto.class_names[c] for c in a.labels] == [given.class_names[c] for c in g.labels]
    for i, rows in enumerate(["0 9 G10\n10 19 G2\n20 29 G0\n", "start,end,label\n0,1,G1\n"]):
        (tmp_path / f"{i}.txt").write_text(rows)
    spec = TableSpec.from_config({"columns": {"a": {"pos": ["x", "y", "z"]}}, "background": "G0"})
    assert vocabulary(sorted(tmp_path.glob("*.txt")), spec) == ["G1", "G2", "G10"]
