"""Issue 21.3: recordings in other layouts (data=table): CSV/Parquet with a header and timestamps, any rate,
resampled to 30 Hz and JIGSAWS's columns; trained, annotated and streamed like the JIGSAWS layout."""

import csv
import json
from types import SimpleNamespace

import numpy as np
import pytest
from omegaconf import OmegaConf

import surgformer.run as training
from surgformer.annotate import main as annotate
from surgformer.checkpoints import load_module
from surgformer.config import run_cli
from surgformer.data.jigsaws import load_task
from surgformer.data.rotations import matrix_to_quat, quat_to_matrix
from surgformer.data.schema import DataError
from surgformer.data.synthetic import write_synthetic
from surgformer.data.table import load_table, parse_table
from surgformer.data.table_map import TableSpec
from surgformer.data.write import default_columns, write_table
from surgformer.errors import ConfigError
from tests.conftest import compose_cfg

SYN = dict(users="BCD", trials_per_user=2, max_seconds=12.0)
MAP = {"columns": default_columns()}


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    """The same synthetic trials in the JIGSAWS layout (30 Hz) and as 100 Hz CSV recordings with quaternions,
    jittered timestamps and dropped samples."""
    d = tmp_path_factory.mktemp("table")
    write_synthetic(d / "jigsaws", seed=0, task="Suturing", **SYN)
    data = load_task(d / "jigsaws", "Suturing", use_cache=False)
    for i, t in enumerate(data.trials):
        write_table(t, d / "csv", hz=100, jitter=0.3, drop=0.02, seed=i)
    return d, data


def _frame_err(a, b):
    """Largest difference per field group of one manipulator (pos, rot, vel, angvel, grip) over the 76 columns."""
    e = np.abs(a.astype(np.float64) - b).reshape(len(a), 4, 19)
    return {f: e[:, :, s].max() for f, s in (("pos", slice(0, 3)), ("rot", slice(3, 12)), ("vel", slice(12, 15)),
                                             ("angvel", slice(15, 18)), ("grip", slice(18, 19)))}


def test_a_100_hz_recording_resamples_to_the_30_hz_frames_and_labels(both):
    d, data = both
    tab = load_table(d / "csv", "Suturing", MAP, use_cache=False)
    assert [t.name for t in tab.trials] == [t.name for t in data.trials]
    assert [t.user for t in tab.trials] == [t.user for t in data.trials]  # users from the file name
    assert [t.number for t in tab.trials] == [t.number for t in data.trials]
    for a, b in zip(data.trials, tab.trials):
        assert len(a) == len(b) and (a.labels == b.labels).all()  # segment times give exactly the frames
        err = _frame_err(a.kinematics, b.kinematics)
        assert err["pos"] < 1e-3 and err["rot"] < 0.02 and err["grip"] < 0.05  # metres, matrix entries, rad
        r = b.kinematics[:, 3:12].reshape(-1, 3, 3).astype(np.float64)
        assert np.allclose(r @ r.transpose(0, 2, 1), np.eye(3), atol=1e-5)  # interpolated rotations stay rotations
    assert not [i for i in tab.issues if i.action != "note"]


def test_rates_layouts_and_derived_fields(both, tmp_path):
    d, data = both
    t = data.trials[0]
    # 50 Hz, rotation matrices instead of quaternions, no velocity columns: velocities derived from the motion
    write_table(t, tmp_path, hz=50, jitter=0.2, quaternions=False, start=1234.5)
    cols = {m: {"pos": f["pos"], "rot": [f"{m}_r{i}{j}" for i in range(1, 4) for j in range(1, 4)],
                "grip": f["grip"]} for m, f in default_columns().items()}
    tab = load_table(tmp_path, "Suturing", {"columns": cols}, use_cache=False)
    (b,) = tab.trials
    assert (b.labels == t.labels).all()  # the clock starts at the first timestamp, whatever it is
    err = _frame_err(t.kinematics, b.kinematics)
    assert err["pos"] < 2e-3 and err["rot"] < 0.05
    assert err["vel"] < 0.02  # m/s: synthetic velocities are the positions' derivative, as the derived ones
    assert any("maps no linear velocity (derived from positions), angular velocity" in i.message for i in tab.issues)
    # angular velocity from rotations: the synthetic rotations integrate the recorded angular velocity
    w_true, w = t.kinematics[5:-5, 15:18], b.kinematics[5:-5, 15:18]
    assert np.median(np.abs(w - w_true)) < 0.1 * np.median(np.abs(w_true)) + 1e-3


def test_quaternions_and_matrices_round_trip():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    r = quat_to_matrix(q)
    assert np.allclose(r @ r.transpose(0, 2, 1), np.eye(3), atol=1e-9) and np.allclose(np.linalg.det(r), 1)
    back = matrix_to_quat(r)
    assert np.allclose(np.abs(np.einsum("ij,ij->i", back, q)), 1, atol=1e-9)  # q or -q: the same rotation
    assert np.allclose(quat_to_matrix(np.array([[0, 0, np.sin(0.5), np.cos(0.5)]]))[0],
                       [[np.cos(1), -np.sin(1), 0], [np.sin(1), np.cos(1), 0], [0, 0, 1]])  # 1 rad about z, x y z w


def _csv(path, header, rows):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


ONE_ARM = {"columns": {"psm_left": {"pos": ["x", "y", "z"]}}, "user": "surgeon", "time_unit": "ms"}


def test_defects_are_named_by_file_and_line_and_the_rest_is_read(tmp_path):
    spec = TableSpec.from_config(ONE_ARM)
    rows = [[i * 10, 0.001 * i, 0.0, 0.0, "S1"] for i in range(200)]
    rows[10][1] = "oops"  # line 12: a cell that is not a number
    rows[20][0] = rows[19][0]  # line 22: a repeated timestamp
    rows = rows[:50] + rows[110:]  # 600 ms without samples
    path = tmp_path / "S1_1.csv"
    _csv(path, ["time", "x", "y", "z", "surgeon"], rows)
    kin, issues, info = parse_table(str(path), path.read_bytes(), spec, max_bad_fraction=0.05)
    msgs = {i.line: i.message for i in issues}
    assert "column 'x': not a finite number; line dropped" in msgs[12]
    assert "timestamp 190 is not after the previous row's" in msgs[22]
    assert "0.61 s since the previous sample (line 51); interpolated across" in msgs[52]  # a gap: bridged, and said
    assert info == {"t0": 0.0, "user": "S1", "span": (0.0, 1.99)}  # span: the first and last row, usable or not
    # x moves 1 mm per 10 ms: 0.1 m/s, so the derived velocity; psm_left is columns 39-57
    assert len(kin) == int(1.99 * 30) + 1 and np.allclose(kin[:, 38], 0.1 * np.arange(len(kin)) / 30, atol=1e-7)
    assert np.allclose(kin[:, 12 + 38], 0.1, atol=1e-5) and not kin[:, :38].any()  # the MTMs: not recorded
    # a header without a mapped column names the key that maps it
    _csv(tmp_path / "bad.csv", ["time", "x", "y", "surgeon"], [[0, 0, 0, "S1"]])
    with pytest.raises(DataError, match=r"bad.csv:1: no column 'z' \(data.table.columns.psm_left.pos names it; set "
                                        r"data.table.columns.psm_left=null if that body is not recorded"):
        parse_table(str(tmp_path / "bad.csv"), (tmp_path / "bad.csv").read_bytes(), spec)
    _csv(tmp_path / "two.csv", ["time", "x", "y", "z", "surgeon"], [[0, 0, 0, 0, "S1"], [10, 0, 0, 0, "S2"]])
    with pytest.raises(DataError, match="two.csv:3: user column 'surgeon' changes from 'S1' to 'S2'"):
        parse_table(str(tmp_path / "two.csv"), (tmp_path / "two.csv").read_bytes(), spec)
    # a folder: the broken recording skipped (named), a bad label line skipped (named), the rest loaded
    (tmp_path / "S1_1.labels.csv").write_text("start,end,gesture\n0,400,G2\n400,x,G3\n500,1990,G19\n600,1990,4\n")
    data = load_table(tmp_path, "T", ONE_ARM, use_cache=False)
    assert [t.name for t in data.trials] == ["S1_1"] and data.users == ["S1"]
    (t,) = data.trials
    assert (t.labels[:12] == 2).all() and t.labels[12] == 0 and (t.labels[18:] == 4).all()
    text = data.summary()
    assert "bad.csv:1: no column 'z'" in text and "two.csv:3: user column" in text
    assert "S1_1.labels.csv:3: expected 'start end G<k>'" in text
    assert "S1_1.labels.csv:4: unknown label 'G19' on 1 row(s) (the labels: G1..G15" in text


def test_the_column_map_is_checked_key_by_key():
    for cfg, msg in [({"columns": {"psm middle": {"pos": ["x", "y", "z"]}}}, "a body.s name is letters, digits and _"),
                     ({"columns": {"psm_left": {"pos": ["x", "y"]}}}, "psm_left.pos must name 3 column"),
                     ({"columns": {"psm_left": {"quat": ["a", "b", "c", "d"]}}}, "must name its position columns"),
                     ({"columns": {"psm_left": {"pos": ["x", "y", "z"], "speed": "v"}}}, "psm_left.speed: not a field"),
                     ({**ONE_ARM, "time_unit": "min"}, "time_unit must be one of s, ms, us, ns"),
                     ({**ONE_ARM, "user": None, "pattern": "[a-z]+"}, "has no \\(\\?P<user>...\\) group"),
                     ({**ONE_ARM, "colums": {}}, "data.table.colums is not a key of data.table")]:
        with pytest.raises(DataError, match=msg):
            TableSpec.from_config(cfg)


def test_parquet_recordings_read_as_csv_ones(both, tmp_path):
    pa, pq = pytest.importorskip("pyarrow"), pytest.importorskip("pyarrow.parquet")
    d, data = both
    src = sorted((d / "csv").glob("Suturing_B001.*"))
    with open(src[0]) as f:
        rows = list(csv.reader(f))
    cols = {h: [float(r[i]) for r in rows[1:]] for i, h in enumerate(rows[0])}
    pq.write_table(pa.table(cols), tmp_path / "Suturing_B001.parquet")
    (tmp_path / "Suturing_B001.labels.csv").write_text(src[1].read_text())
    tab = load_table(tmp_path, "Suturing", {**MAP, "files": "*.parquet"}, use_cache=False)
    ref = load_table(d / "csv", "Suturing", MAP, use_cache=False).trials[0]
    assert np.array_equal(tab.trials[0].kinematics, ref.kinematics) and (tab.trials[0].labels == ref.labels).all()


def test_data_table_is_checked_before_anything_is_read(tmp_path):
    with pytest.raises(ConfigError, match="data=table needs data.root"):
        training.train(compose_cfg("data=table", output_dir=tmp_path / "a"))
    with pytest.raises(ConfigError, match="data.table.colums is not a key of data.table"):
        training.train(compose_cfg("data=table", f"data.root={tmp_path}", "+data.table.colums=1",
                                   output_dir=tmp_path / "b"))


@pytest.mark.slow
def test_trained_annotated_and_streamed_like_the_jigsaws_layout(both, tmp_path, capsys):
    """The issue's check: the 100 Hz CSV recordings train, annotate and stream through data=table to the labels
    the same data gives in the JIGSAWS layout at 30 Hz (within resampling)."""
    d, _ = both
    common = ["data.synthetic.users=BCD", "trainer.max_epochs=3", "trainer.enable_progress_bar=false",
              "model.stages=1", "model.layers=4", "cv.fold=D", "data.task=Suturing"]
    runs = {"jigsaws": ["data=jigsaws", f"data.root={d / 'jigsaws'}"],
            "table": ["data=table", f"data.root={d / 'csv'}"]}
    rec = {}
    for name, args in runs.items():
        training.train(compose_cfg(*common, *args, output_dir=tmp_path / name))
        rec[name] = json.loads((tmp_path / name / "metrics.json").read_text())
    assert rec["table"]["split"] == rec["jigsaws"]["split"]  # the same users, trials and folds
    assert rec["table"]["metrics"]["test/acc"] == pytest.approx(rec["jigsaws"]["metrics"]["test/acc"], abs=0.03)
    # annotate: the table-trained model reads the CSV recordings with the column map its checkpoint keeps
    for name, folder in (("csv", d / "csv"), ("txt", d / "jigsaws" / "Suturing" / "kinematics" / "AllGestures")):
        assert run_cli(annotate, ["--ckpt", str(tmp_path / "table"), "--input", str(folder), "--out",
                                  str(tmp_path / f"ann_{name}")]) == 0
    labels = {}
    for name in ("csv", "txt"):
        post = np.genfromtxt(tmp_path / f"ann_{name}" / "Suturing_D001.posteriors.csv", delimiter=",", skip_header=1)
        labels[name] = post[:, -16:].argmax(1)
    assert (labels["csv"] == labels["txt"]).mean() > 0.97
    assert "Against the transcriptions" in (tmp_path / "ann_csv" / "summary.md").read_text()  # the label tables
    # stream: the CSV replayed at 30 Hz gives the labels the JIGSAWS file gives
    from surgformer import stream

    ckpt = tmp_path / "table" / "checkpoints" / "last.ckpt"
    assert load_module(ckpt).layout == TableSpec.from_config(MAP).as_dict()  # what annotate and stream read with
    out = {}
    for name, f in (("csv", d / "csv" / "Suturing_D001.csv"),
                    ("txt", d / "jigsaws" / "Suturing" / "kinematics" / "AllGestures" / "Suturing_D001.txt")):
        res = tmp_path / f"{name}.out"
        assert run_cli(stream.main, ["--ckpt", str(ckpt), "--replay", str(f), "--out", str(res)]) == 0
        out[name] = [row.split(",")[2].split()[0] for row in res.read_text().splitlines()[1:]]
    assert len(out["csv"]) == len(out["txt"]) and np.mean([a == b for a, b in zip(out["csv"], out["txt"])]) > 0.95


def test_the_dvrk_example_in_the_docs_reads_a_dvrk_style_recording(both, tmp_path):
    """docs/data.md's example config, merged over conf/data/table.yaml as Hydra merges it, reads a recording
    with those columns (nanosecond stamps, a user column, PSMs only)."""
    from omegaconf import OmegaConf

    from tests.conftest import REPO

    doc = (REPO / "docs" / "data.md").read_text().split("A dVRK-style example")[1]
    example = OmegaConf.create(doc.split("```yaml\n")[1].split("```")[0])
    cfg = OmegaConf.merge(OmegaConf.load(REPO / "conf" / "data" / "table.yaml"), example)
    table = OmegaConf.to_container(cfg.table)
    _, data = both
    t = data.trials[0]
    kin = t.kinematics.astype(np.float64)
    quat = {g: matrix_to_quat(kin[:, 19 * g + 3:19 * g + 12].reshape(-1, 3, 3)) for g in (2, 3)}
    header = ["header_stamp", "operator"]
    cols = [np.arange(len(kin)) * round(1e9 / 30) + 1_700_000_000_000_000_000, None]
    for psm, g in (("PSM2", 2), ("PSM1", 3)):  # PSM2 is the left tool, PSM1 the right
        header += [f"{psm}_{a}" for a in ("x", "y", "z", "qx", "qy", "qz", "qw", "jaw")]
        cols += [kin[:, 19 * g + i] for i in range(3)] + list(quat[g].T) + [kin[:, 19 * g + 18]]
    rows = [[int(cols[0][i]), "expert1", *(f"{c[i]:.9g}" for c in cols[2:])] for i in range(len(kin))]
    _csv(tmp_path / "session_1.csv", header, rows)
    (tmp_path / "session_1.labels.csv").write_text("start,end,gesture\n1700000000000000000,1700000001000000000,G1\n")
    loaded = load_table(tmp_path, "Suturing_dVRK", table, use_cache=False)
    (trial,) = loaded.trials
    assert trial.user == "expert1" and (trial.labels[:30] == 1).all() and not trial.labels[30:].any()
    got = trial.kinematics.astype(np.float64)
    for g in (2, 3):  # the PSMs as recorded (on the 30 Hz frames already); velocities derived; the MTMs absent
        c = 19 * g
        assert np.abs(got[:, c:c + 12] - kin[:, c:c + 12]).max() < 1e-5
        assert np.abs(got[:, c + 12:c + 15] - kin[:, c + 12:c + 15]).max() < 1e-3
        assert np.allclose(got[:, c + 18], kin[:, c + 18], atol=1e-6)
    assert not got[:, :38].any()


def test_a_louo_sweep_over_recordings_finds_their_users(both, tmp_path):
    from omegaconf import OmegaConf

    from surgformer.config import data_fingerprint, louo_users

    d, _ = both
    cfg = compose_cfg("data=table", f"data.root={d / 'csv'}", "sweep=louo")
    assert louo_users(cfg.data) == "B,C,D"  # what `-m sweep=louo` sweeps cv.fold over
    # by a user column instead of the file name: every recording of one surgeon
    for f in sorted((d / "csv").glob("Suturing_[BC]00?.csv")):
        rows = f.read_text().splitlines()
        who = "ann" if "_B" in f.name else "bob"
        (tmp_path / f.name).write_text("\n".join([rows[0] + ",who", *(r + f",{who}" for r in rows[1:])]) + "\n")
        (tmp_path / f.name.replace(".csv", ".labels.csv")).write_text(
            (d / "csv" / f.name.replace(".csv", ".labels.csv")).read_text())
    by_column = OmegaConf.merge(cfg.data, {"root": str(tmp_path), "table": {"user": "who"}})
    assert louo_users(by_column) == "ann,bob"
    before = data_fingerprint(by_column)
    (tmp_path / "Suturing_B001.labels.csv").write_text("start,end,gesture\n0,1,G1\n")
    assert data_fingerprint(by_column) != before  # an edited label table is new data: no stale reuse


def test_a_recording_without_timestamps_reads_at_its_stated_rate(both, tmp_path):
    """data.table.hz: row k at k / hz s. A 60 Hz recording with its time column removed reads as with it."""
    d, data = both
    src = write_table(data.trials[0], tmp_path / "timed", hz=60)
    with open(src) as f:
        rows = list(csv.reader(f))
    (tmp_path / "bare").mkdir()
    with open(tmp_path / "bare" / src.name, "w", newline="") as f:
        csv.writer(f).writerows([r[1:] for r in rows])  # the time column dropped
    (tmp_path / "bare" / (src.stem + ".labels.csv")).write_text((src.parent / (src.stem + ".labels.csv")).read_text())
    timed = load_table(tmp_path / "timed", "Suturing", MAP, use_cache=False).trials[0]
    bare = load_table(tmp_path / "bare", "Suturing", {**MAP, "hz": 60}, use_cache=False).trials[0]
    # (the written timestamps have 6 decimals: the same samples to float precision)
    assert np.allclose(timed.kinematics, bare.kinematics, atol=1e-5) and (timed.labels == bare.labels).all()
    with pytest.raises(DataError, match="no column 'time'"):  # without hz the time column is required
        load_table(tmp_path / "bare", "Suturing", MAP, use_cache=False)
    with pytest.raises(DataError, match="data.table.hz must be a sampling rate"):
        TableSpec.from_config({**MAP, "hz": -3})


def test_a_column_map_replaces_the_preset_and_its_hints_name_it(tmp_path):
    one = {"psm_left": {"pos": ["x", "y", "z"], "vel": ["vx", "vy", "vz"]}}
    cfg = compose_cfg("data=table", f"data.root={tmp_path}",
                      "data.table.columns={psm_left:{pos:[x,y,z],vel:[vx,vy,vz]}}")
    table = OmegaConf.to_container(cfg.data.table, resolve=True)
    assert table["columns"] == one  # nothing of the preset's four manipulators merged in
    assert set(TableSpec.from_config(table).columns) == {"psm_left"}
    assert TableSpec.from_config({"columns": "synthetic"}).columns == TableSpec.from_config(MAP).columns
    with pytest.raises(DataError, match="names no preset"):
        TableSpec.from_config({"columns": "dvrk"})
    # a missing velocity column: the fix is to leave velocity out (it is derived), not to drop the body
    err = TableSpec.from_config({"columns": one}).missing("rec.csv", ["time", "x", "y", "z"], ":1")
    assert "set data.table.columns.psm_left.vel=null if it is not recorded (then derived from the positions)" \
        in str(err)
    err = TableSpec.from_config({"columns": one}).missing("rec.csv", ["time", "vx", "vy", "vz"], ":1")
    assert "set data.table.columns.psm_left=null if that body is not recorded" in str(err)


def test_a_label_table_without_its_recording_is_named(both, tmp_path):
    d, data = both
    write_table(data.trials[0], tmp_path)
    (tmp_path / "Suturing_Z009.labels.csv").write_text("start,end,gesture\n0,1,G1\n")
    tab = load_table(tmp_path, "Suturing", MAP, use_cache=False)
    (issue,) = [i for i in tab.issues if "Z009" in i.path]
    assert issue.action == "skipped" and "a label table without its recording (no Suturing_Z009.*" in issue.message


def test_annotate_writes_a_recordings_own_frame_numbers_and_its_learnt_gestures(tmp_path):
    """A 30 Hz table whose first 30 rows are unusable: the transcription's frames count from the file's first row
    (those rows stay unlabelled), so a boundary at row 91 is frame 91; the posteriors list the gestures learnt."""
    import torch

    from surgformer.annotate import annotate as annotate_one

    n = 150
    g = np.r_[[2] * 90, [5] * 60]  # the gesture of each row: G5 from row 91 (1-based)
    x = g * 0.01
    x[:30] = np.nan  # the first 30 rows unusable: dropped by the reader
    _csv(tmp_path / "rec.csv", ["time", "x", "y", "z"], [[i / 30, x[i], 0, 0] for i in range(n)])
    spec = TableSpec.from_config({"columns": {"psm_left": {"pos": ["x", "y", "z"]}}})

    class Reads:  # a recogniser that reads the gesture off the psm_left x position
        n_classes, spec, rate_step = 16, SimpleNamespace(obs=1), 1
        log_prior = torch.full((16,), -100.0).index_fill_(0, torch.tensor([2, 5]), -1.0)

        def frame_posteriors(self, kin):
            return np.eye(16)[np.round(kin[:, 38] / 0.01).astype(int)]

    annotate_one([Reads()], tmp_path / "rec.csv", tmp_path, 0.5, spec)
    assert (tmp_path / "rec.txt").read_text().split("\n")[:2] == ["31 90 G2", "91 150 G5"]
    with open(tmp_path / "rec.posteriors.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["frame", "time_s", "G2", "G5"] and len(rows) == 1 + n
    assert rows[1][:2] == ["1", "0.000000"] and rows[1][2:] == ["", ""]  # an unusable first row: unlabelled
    assert rows[91][0] == "91" and rows[91][2:] == ["0.0000", "1.0000"]


def test_labels_as_the_dataset_writes_them(tmp_path):
    """Frame-numbered label tables (0-based, end inclusive, no header, whitespace) with the dataset's own names
    and a background label: idle is class 0 (as unlabelled frames), reach 1, grasp 2; an unknown label is said
    once however many rows carry it; annotate writes the names back and scores with and without the background."""
    import torch

    from surgformer.annotate import annotate as annotate_one

    n = 150
    _csv(tmp_path / "P1_a1.csv", ["x", "y", "z"], [[i * 1e-3, 0, 0] for i in range(n)])
    (tmp_path / "P1_a1.labels.csv").write_text("0 29 idle\n30 89 reach\n90 149 grasp\n")
    table = {"columns": {"psm_left": {"pos": ["x", "y", "z"]}}, "hz": 30, "gestures": ["reach", "grasp"],
             "background": "idle", "label_frames": 0, "label_end": "inclusive"}
    (t,) = load_table(tmp_path, "T", table, use_cache=False).trials
    assert (t.labels[:30] == 0).all() and (t.labels[30:90] == 1).all() and (t.labels[90:] == 2).all()
    # 1-based, end exclusive, a label the dataset does not have on two rows: one message
    (tmp_path / "P1_a1.labels.csv").write_text("1 31 idle\n31 91 reach\n91 121 wave\n121 151 wave\n")
    data = load_table(tmp_path, "T", {**table, "label_frames": 1, "label_end": "exclusive"}, use_cache=False)
    (t,) = data.trials
    assert (t.labels[30:90] == 1).all() and (t.labels[90:] == 0).all()
    (issue,) = [i for i in data.issues if "wave" in i.message]
    assert issue.line == 3 and "unknown label 'wave' on 2 row(s) (the labels: reach, grasp" in issue.message
    with pytest.raises(DataError, match="label_frames: frame-numbered label tables need the recordings' rate"):
        TableSpec.from_config({**table, "hz": None})
    with pytest.raises(DataError, match="gestures must list 1 to 15 different label names"):
        TableSpec.from_config({**table, "gestures": ["a", "a"]})

    class Reads:  # a recogniser that reads the class off the position: reach, then grasp
        n_classes, spec, rate_step = 16, SimpleNamespace(obs=1), 1
        log_prior = torch.full((16,), -100.0).index_fill_(0, torch.tensor([0, 1, 2]), -1.0)

        def frame_posteriors(self, kin):
            return np.eye(16)[np.where(kin[:, 38] < 0.09, 1, 2)]

    (tmp_path / "out").mkdir()
    (tmp_path / "P1_a1.labels.csv").write_text("0 29 idle\n30 89 reach\n90 149 grasp\n")
    _, scores = annotate_one([Reads()], tmp_path / "P1_a1.csv", tmp_path / "out", 0.5, TableSpec.from_config(table))
    # idle's 30 frames read as reach: wrong with the background, not counted without it
    assert scores["frame_acc"] == pytest.approx(0.8) and scores["frame_acc_no_bg"] == 1.0
    assert scores["edit"] == pytest.approx(2 / 3) and scores["edit_no_bg"] == scores["f1@50_no_bg"] == 1.0
    assert (tmp_path / "out" / "P1_a1.txt").read_text().split("\n")[:2] == ["1 90 reach", "91 150 grasp"]
    with open(tmp_path / "out" / "P1_a1.posteriors.csv") as f:
        assert next(csv.reader(f)) == ["frame", "time_s", "idle", "reach", "grasp"]


def test_a_module_names_the_datasets_classes_and_its_background():
    """What the plots and the trial scores read: the column map's names, class 0 its declared background."""
    from surgformer.regimes import make_module

    m = make_module("gesture_recog", model={"name": "mstcn", "stages": 1, "layers": 2, "width": 4}, hz=10)
    assert m.class_names[:3] == ["G0", "G1", "G2"] and m.background is None
    m.layout = TableSpec.from_config({"columns": {"psm_left": {"pos": ["x", "y", "z"]}}, "hz": 30,
                                      "gestures": ["reach", "grasp"], "background": "idle"}).as_dict()
    assert m.class_names == ["idle", "reach", "grasp"] and m.background == 0


def test_euler_angles_in_either_convention_and_rotation_jumps():
    from surgformer.data.rotations import euler_to_matrix

    rx = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])  # 90 degrees about x
    ry = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]])  # 90 degrees about y
    assert np.allclose(euler_to_matrix(np.array([[90.0, 0, 0]]), "xyz")[0], rx)
    assert np.allclose(euler_to_matrix(np.array([[90.0, 90, 0]]), "xyz")[0], ry @ rx)  # fixed axes: x first
    assert np.allclose(euler_to_matrix(np.array([[90.0, 90, 0]]), "XYZ")[0], rx @ ry)  # moving axes
    a = np.random.default_rng(0).uniform(-np.pi, np.pi, (20, 3))
    assert np.allclose(euler_to_matrix(a, "XYZ", degrees=False), euler_to_matrix(a[:, ::-1], "zyx", degrees=False))
    # a recording's yaw sweeping through +-180 degrees (a wrap, no jump), then one turn of 120 degrees in a sample
    n = 60
    yaw = np.r_[np.linspace(170, 190, 30), np.linspace(190, 200, 30)]
    yaw = (yaw + 180) % 360 - 180
    yaw[45:] += 120
    rows = [[i / 30, 0, 0, 0, 0, 0, yaw[i]] for i in range(n)]
    table = {"columns": {"psm_left": {"pos": ["x", "y", "z"], "euler": ["r", "p", "yaw"]}}, "euler": "xyz"}
    with_q = {"columns": {"psm_left": {"pos": ["x", "y", "z"], "quat": ["qx", "qy", "qz", "qw"]}}}
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        _csv(Path(d) / "e.csv", ["time", "x", "y", "z", "r", "p", "yaw"], rows)
        q = np.c_[np.zeros((n, 2)), np.sin(np.radians(yaw) / 2), np.cos(np.radians(yaw) / 2)]
        _csv(Path(d) / "q.csv", ["time", "x", "y", "z", "qx", "qy", "qz", "qw"],
             [[i / 30, 0, 0, 0, *q[i]] for i in range(n)])
        kin_e, issues, _ = parse_table(str(Path(d) / "e.csv"), (Path(d) / "e.csv").read_bytes(),
                                       TableSpec.from_config(table))
        kin_q, _, _ = parse_table(str(Path(d) / "q.csv"), (Path(d) / "q.csv").read_bytes(),
                                  TableSpec.from_config(with_q))
    assert np.allclose(kin_e[:, 41:50], kin_q[:, 41:50], atol=1e-5)  # the same rotations, the wrap included
    (jump,) = [i for i in issues if "turns" in i.message]
    assert jump.line == 47 and "psm_left turns 120 degrees since the previous sample (line 46)" in jump.message
    with pytest.raises(DataError, match="data.table.euler must name three axes"):
        TableSpec.from_config({**table, "euler": "xYz"})
    with pytest.raises(DataError, match="give one of rot"):
        TableSpec.from_config({"columns": {"psm_left": {"pos": ["x", "y", "z"], "euler": ["a", "b", "c"],
                                                        "quat": ["a", "b", "c", "d"]}}})
