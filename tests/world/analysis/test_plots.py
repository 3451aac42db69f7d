"""``rac plot``: every figure from the .mcap alone, the numbers behind them, and skipped figures."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from matplotlib.image import imread
from test_runlog import START_NS, SYNTHETIC, LogBuilder, _truth, chunk_indexes, copy_log

from protocol.records import FaultBatch, FaultDecision, ProcessFaultMsg, StatusMsg
from world import cli
from world.analysis.plots import FIGURES, _filled, plot_all
from world.analysis.runlog import read_run
from world.analysis.series import clock_offsets, fault_periods, flood_latency, link_losses, sender_losses

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def alone(lockstep_log, tmp_path_factory):
    """A run's .mcap copied alone into a fresh folder: nothing of the run is reachable beside it."""
    folder = tmp_path_factory.mktemp("alone")
    path = folder / "run.mcap"
    shutil.copyfile(lockstep_log, path)
    return path


def assert_png(path, *, min_side=200):
    assert path.read_bytes()[:8] == PNG
    image = imread(path)
    assert min(image.shape[:2]) >= min_side
    assert image[..., :3].std() > 0.01  # not a blank canvas


def test_every_figure_is_drawn_from_the_log_alone(alone, tmp_path, capsys):
    out = tmp_path / "figures"
    assert cli.main(["plot", str(alone), "--out", str(out)]) == 0
    printed = capsys.readouterr()
    paths = printed.out.split()
    assert paths == [str(out / f"{name}.png") for name in FIGURES]
    assert printed.err == ""
    for path in paths:
        assert_png(out / path.rsplit("/", 1)[1])


def test_the_default_folder_is_beside_the_log(alone, tmp_path):
    log = tmp_path / "x.mcap"
    shutil.copyfile(alone, log)
    assert cli.main(["plot", str(log)]) == 0
    assert sorted(p.name for p in (tmp_path / "x-plots").iterdir()) == sorted(f"{n}.png" for n in FIGURES)


def test_an_unwritable_out_is_one_error_line_and_status_2(alone, tmp_path, capsys):
    """A file where the folder should go, and a folder this user cannot create: the log is left as it was."""
    before = alone.read_bytes()
    for out in (alone, tmp_path / "file" / "figures", "/proc/rac-figures"):
        (tmp_path / "file").write_text("not a folder")
        assert cli.main(["plot", str(alone), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"rac: error: --out: expected a folder this user can write, got {out}: "), err
        assert err.count("\n") == 1
    assert alone.read_bytes() == before


def test_a_robot_the_run_did_not_have_is_bad_input_before_any_figure(alone, tmp_path, capsys):
    out = tmp_path / "none"
    assert cli.main(["plot", str(alone), "--robot", "42", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rac: error: --robot: expected a robot of the log's run, 0 to ") and err.count("\n") == 1
    assert not out.exists()
    assert cli.main(["plot", str(alone), "--robot", "1", "--out", str(out)]) == 0


def test_a_truncated_log_still_plots_and_says_so(alone, tmp_path, capsys):
    chunks = chunk_indexes(alone)
    path = copy_log(alone, tmp_path, "cut.mcap")
    with path.open("r+b") as f:
        f.truncate(chunks[len(chunks) * 2 // 3].chunk_start_offset + 50)
    assert cli.main(["plot", str(path), "--out", str(tmp_path / "cut")]) == 0
    err = capsys.readouterr().err
    assert err.startswith("note: truncated: no footer")
    drawn = sorted(p.name for p in (tmp_path / "cut").iterdir())
    assert "fig4_trajectories.png" in drawn and "modes.png" in drawn and "cost.png" in drawn
    for name in drawn:
        assert_png(tmp_path / "cut" / name)


def test_figures_without_their_data_are_skipped_with_the_reason(tmp_path):
    b = LogBuilder(tmp_path / "bare.mcap", with_context=False)
    b.add("/world/status", StatusMsg(status="waiting", t=0.0), t=0.0)
    done = {p.name: p for p in plot_all(read_run(b.close()), tmp_path / "out")}
    assert set(done) == set(FIGURES)
    assert done["fig3_weighting_functions"].skipped == "no robot state message with an estimate of phi in the log"
    assert done["cost"].skipped == "no ground-truth samples (/world/truth)"
    assert done["modes"].skipped == "no robot state messages in the log"
    assert done["flood_latency"].skipped.startswith("no robot entered explore")
    assert done["clock_offset"].skipped == "no robot state messages in the log"
    assert done["loss"].path is not None  # the sequence gaps per sender need nothing but messages
    assert all(p.path is None for name, p in done.items() if name != "loss")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["loss.png"]


def test_cost_without_a_k_means_reference_says_so(tmp_path):
    b = LogBuilder(tmp_path / "nok.mcap", with_context=False)
    for k in range(10):
        b.add("/world/truth", _truth(3, 0.5 * k, 1.0 / (k + 1), consensus=0.1 / (k + 1)), t=0.5 * k)
    run = read_run(b.close())
    assert run.kmeans_cost is None
    done = {p.name: p for p in plot_all(run, tmp_path / "out")}
    assert done["cost"].path is not None and done["convergence"].path is not None


# ----------------------------------------------------------------------------- the numbers behind the figures


def test_flood_latencies_are_within_n_T(alone):
    run = read_run(alone)
    fl = flood_latency(run)
    assert sorted(fl.latencies) == list(range(run.n))
    dt = run.scenario.run.dt
    assert fl.n_T == pytest.approx(run.n * run.scenario.control.tdma_period)
    values = np.array(list(fl.latencies.values()))
    assert (values >= -1e-9).all() and (values <= fl.n_T + dt + 1e-9).all()
    # the last robot into explore is the one whose event defines the origin
    explore = [c.t for c in run.mode_changes() if c.kind == "mode" and c.value == "explore"]
    assert fl.last_explore == max(explore)


@pytest.mark.processes
def test_clock_offsets_are_small_without_clock_faults(real_run):
    run = read_run(real_run[3])
    for i in range(run.n):
        t, offset = clock_offsets(run, i)
        assert t.shape == offset.shape == (run.channels[f"/robot/{i}/state"].count,)
        assert np.all(np.diff(t) >= 0)
        late = offset[t > 1.0]  # once running, a state is received within a tick or two of its stamp
        assert np.median(np.abs(late)) < 0.25


def test_configured_and_measured_loss_per_link(tmp_path):
    b = LogBuilder(
        tmp_path / "loss.mcap",
        overrides=(
            *SYNTHETIC,
            "faults.loss=bernoulli",
            "faults.loss_rate=0.2",
            "faults.scope=flood",
            "faults.active_until=10.0",
        ),
    )
    flood = [
        FaultDecision(0.1 * k, "flood", 0, 1, k, "loss" if k % 5 == 0 else "deliver", () if k % 5 == 0 else (0.0,))
        for k in range(50)
    ]
    states = [FaultDecision(0.1 * k, "state", 0, 1, k, "deliver", (0.0,)) for k in range(50)]  # out of scope
    late = [FaultDecision(11.0 + k, "flood", 0, 1, 100 + k, "deliver", (0.0,)) for k in range(5)]  # after the end
    b.add("/faults/1", FaultBatch(receiver=1, decisions=tuple(flood + states + late)), t=5.0)
    b.add(
        "/faults/2",
        FaultBatch(
            receiver=2,
            decisions=(
                FaultDecision(1.0, "flood", 1, 2, 0, "partition", ()),
                FaultDecision(1.1, "flood", 1, 2, 1, "deliver", (0.0,)),
            ),
        ),
        t=5.0,
    )
    links = {(x.sender, x.receiver): x for x in link_losses(read_run(b.close()))}
    assert set(links) == {(0, 1), (1, 2)}
    assert links[(0, 1)].decisions == 50 and links[(0, 1)].measured == pytest.approx(0.2)
    assert links[(0, 1)].configured == 0.2
    assert links[(1, 2)].measured == 0.0 and links[(1, 2)].other_lost == {"partition": 1}


def test_sender_losses_come_from_sequence_gaps(alone):
    run = read_run(alone)
    losses = sender_losses(run)
    assert set(losses) == {f"robot {i}" for i in range(run.n)} | {"world"}
    assert sum(received for _missing, received in losses.values()) == run.records
    assert sum(missing for missing, _received in losses.values()) == run.recorder_summary.sequences.total_gaps


def test_fault_periods_pair_pauses_with_resumes(tmp_path):
    b = LogBuilder(tmp_path / "p.mcap", with_context=False)
    for kind, robot, t in (
        ("pause", 1, 2.0),
        ("resume", 1, 3.5),
        ("crash", 2, 4.0),
        ("crash", 0, 1.0),
        ("restart", 0, 2.5),
    ):
        b.add("/faults/processes", ProcessFaultMsg(kind=kind, robot=robot, t=t), t=t)
    for k in range(12):
        b.add("/world/truth", _truth(3, 0.5 * k, 1.0, alive=[not 2 <= k < 5, True, k < 8]), t=0.5 * k)
    periods = fault_periods(read_run(b.close()))
    assert periods[0] == [(1.0, 2.5, "crashed"), (1.0, 2.5, "dead")]  # back after its restart
    assert periods[1] == [(2.0, 3.5, "paused")]
    assert periods[2] == [(4.0, 5.5, "crashed"), (4.0, 5.5, "dead")]


def test_gaps_in_a_trajectory_hold_the_last_position():
    traj = np.full((5, 2, 2), np.nan)
    traj[1:3, 0] = [[0.1, 0.2], [0.3, 0.4]]
    traj[:, 1] = np.arange(10).reshape(5, 2)
    out = _filled(traj)
    np.testing.assert_array_equal(out[:, 0], [[0.1, 0.2], [0.1, 0.2], [0.3, 0.4], [0.3, 0.4], [0.3, 0.4]])
    np.testing.assert_array_equal(out[:, 1], traj[:, 1])


def test_run_time_uses_the_start_message(tmp_path):
    b = LogBuilder(tmp_path / "t.mcap", with_context=False)
    run = read_run(b.close())
    assert run.start_unix_ns == START_NS
    assert run.run_time(START_NS + 2_500_000_000) == pytest.approx(2.5)
