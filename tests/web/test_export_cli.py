"""Export (self-contained HTML / .viser), the static figure and the CLI commands."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from browser import ARGS, CHROMIUM, SCENE_CLIP, VIEWPORT, color_share, drawn_share, scene_pixels
from PIL import Image
from playwright.sync_api import sync_playwright
from typer.testing import CliRunner
from viewer_fixtures import make_result

from web.scene import OBJECT_COLOR
from worker.cli import app as cli

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def result_file(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("res") / "plan.json"
    p.write_text(make_result().model_dump_json())
    return p


def test_view_export_html_opens_offline_and_plays(result_file, tmp_path):
    out = tmp_path / "plan.html"
    r = CliRunner().invoke(cli, ["view", str(result_file), "--export", str(out)])
    assert r.exit_code == 0, r.output
    # one line saying where the page is, not the private server's address panel
    assert r.output.strip().splitlines() == [f"exported {out}"], r.output
    html = out.read_text()
    assert "__VISER_EMBED_DATA__" in html and len(html) > 100_000
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            page = b.new_page(viewport=VIEWPORT)
            requests: list[str] = []
            page.on("request", lambda req: requests.append(req.url))
            page.goto(out.as_uri())
            page.wait_for_selector("canvas", timeout=30000)
            # The recording plays: the disk rolls to the right, so the frames differ.
            frames = []
            deadline = time.monotonic() + 25
            while time.monotonic() < deadline and len(frames) < 2:
                page.wait_for_timeout(1500)
                img = scene_pixels(page.screenshot(clip=SCENE_CLIP))
                if color_share(img, OBJECT_COLOR) > 0.002:
                    frames.append(img)
                    page.wait_for_timeout(2500)
            assert frames, "the exported page never showed the disk"
            # not blank (a blank page gives 0); the first frame may precede the edges' labels,
            # so judge the fuller of the two
            assert max(drawn_share(f) for f in frames) > 0.004
            assert len(frames) == 2
            moved = np.mean(np.any(np.abs(frames[0] - frames[1]) > 30, axis=2))
            assert moved > 0.002, "the exported recording does not animate"
            # Self-contained: nothing but the file itself (and inline data) is fetched.
            remote = [u for u in requests if u.startswith(("http:", "https:", "ws:"))]
            assert remote == []
        finally:
            b.close()


def test_view_export_viser_recording(result_file, tmp_path):
    out = tmp_path / "plan.viser"
    r = CliRunner().invoke(cli, ["view", str(result_file), "--export", str(out)])
    assert r.exit_code == 0, r.output
    data = out.read_bytes()
    assert len(data) > 1000
    # viser's format: an 8-byte little-endian size of the zstd-compressed payload, then zstd.
    import zstandard

    inner = zstandard.ZstdDecompressor().decompress(data[8:])
    assert int.from_bytes(data[:8], "little") == len(inner)
    for bad, what in [("x.gif", "'.gif'"), ("noext", "'noext'"), (".", "a directory")]:
        r = CliRunner().invoke(cli, ["view", str(result_file), "--export", str(tmp_path / bad)])
        assert r.exit_code == 2 and f"export to a .html or .viser file, not {what}" in r.output


def test_figure_command_writes_paper_style_png(result_file, tmp_path):
    out = tmp_path / "fig.png"
    r = CliRunner().invoke(cli, ["figure", str(result_file), "-o", str(out), "--frames", "4"])
    assert r.exit_code == 0, r.output
    assert "figure written" in r.output
    img = np.asarray(Image.open(out).convert("RGB"), dtype=np.int16)
    assert img.shape[0] > 500 and img.shape[1] > 1000
    # The filmstrip shows the blue disk; the panels have coloured curves.
    assert color_share(img, OBJECT_COLOR, tol=50) > 0.002
    assert drawn_share(img) > 0.01


def test_figure_refuses_what_it_cannot_draw_or_write_before_drawing(result_file, tmp_path):
    cases = [
        (["--frames", "0"], "frames must be in [1, 24], not 0"),
        (["--frames", "100000"], "frames must be in [1, 24], not 100000"),
        (["--dpi", "0"], "dpi must be in [20, 600], not 0"),
        (["-o", str(tmp_path / "f.txt")], "matplotlib cannot write '.txt' figures; one of"),
        (["-o", str(tmp_path)], f"{tmp_path} is a directory"),
    ]
    for args, why in cases:
        r = CliRunner().invoke(cli, ["figure", str(result_file), *args])
        assert r.exit_code == 2 and why in r.output, (args, r.output)
    assert list(tmp_path.iterdir()) == []
    r = CliRunner().invoke(cli, ["figure", str(result_file), "-o", str(tmp_path / "fig")])
    assert r.exit_code == 0 and f"figure written to {tmp_path / 'fig.png'}" in r.output
    assert Image.open(tmp_path / "fig.png").format == "PNG"  # the file it names


def test_figure_and_export_under_a_file_name_the_file_in_the_way(result_file, tmp_path):
    """mkdir's "File exists" had been the message, of a path that does not exist."""
    (tmp_path / "afile").write_text("")
    cmds = (["figure", str(result_file), "-o"], ["view", str(result_file), "--export"])
    for cmd, sub in [(c, s) for c in cmds for s in ("", "sub")]:  # the parent, or above it
        name = "fig.png" if cmd[0] == "figure" else "plan.html"
        out = tmp_path / "afile" / sub / name if sub else tmp_path / "afile" / name
        r = CliRunner().invoke(cli, [*cmd, str(out)])
        assert r.exit_code == 2, r.output
        assert f"cannot write {out}: {tmp_path / 'afile'} is not a directory" in r.output


def test_an_export_replaces_the_last_whole_or_not_at_all(tmp_path, monkeypatch):
    from worker import files

    out = tmp_path / "plan.html"
    out.write_text("the last export")

    def fail(*_a, **_k):  # noqa: ANN002, ANN003
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(files.os, "replace", fail)
    with pytest.raises(OSError):
        files.replace_file(out, b"<html>half")
    assert out.read_text() == "the last export" and list(tmp_path.iterdir()) == [out]


def test_cli_rejects_a_file_that_is_not_a_result(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"hello": 1}')
    binary = tmp_path / "bin.json"
    binary.write_bytes(b"\xff\xfe")
    cmds = [["figure", str(bad)], ["view", str(bad)], ["view", str(tmp_path / "none.json")]]
    cmds += [["check", str(binary)], ["view", str(tmp_path)]]
    for cmd in cmds:
        r = CliRunner().invoke(cli, cmd)
        assert r.exit_code == 2, (cmd, r.output)


def test_cli_commands_are_registered():
    r = CliRunner().invoke(cli, ["--help"])
    for name in ("viewer", "view", "figure"):
        assert name in r.output
    r = CliRunner().invoke(cli, ["viewer", "--help"])
    assert "--api" in r.output and "--port" in r.output


def test_view_and_viewer_refuse_a_port_in_use(result_file):
    """viser would move to the next free port, and the URL printed would be wrong."""
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = str(taken.getsockname()[1])
        for cmd in (["view", str(result_file), "--port", port], ["viewer", "--port", port]):
            r = CliRunner().invoke(cli, cmd)
            assert r.exit_code == 2, (cmd, r.output)
            assert f"port {port} on 127.0.0.1 is in use: choose another (--port)" in r.output


def test_figure_draws_each_intervals_force_over_the_whole_interval(monkeypatch, tmp_path):
    """A force is constant over [t_k, t_{k+1}); steps at the midpoints had drawn the first
    and last intervals half wide."""
    import matplotlib.pyplot as plt

    from web.figure import render_figure

    result = make_result()
    kept = []
    monkeypatch.setattr(plt, "close", kept.append)
    render_figure(result, tmp_path / "f.png", frames=2, dpi=60)
    t = result.trajectory.t
    lines = [ln for ax in kept[0].axes for ln in ax.get_lines()]
    steps = [ln for ln in lines if ln.get_drawstyle() == "steps-post"]
    assert steps, "no force panel drawn as steps"
    for ln in steps:
        x, y = ln.get_xdata(), ln.get_ydata()
        assert x[0] == t[0] and x[-1] == t[-1] and len(x) == len(t)
        assert y[-1] == y[-2]


def test_viewer_refuses_an_api_that_is_not_a_url():
    """It had started, every request of the page failing."""
    for bad in (
        "notaurl",
        "127.0.0.1:8000",
        "ftp://host",
        "https://[::1",
        "http://h:abc",
        "http://h:99999",
    ):
        r = CliRunner().invoke(cli, ["viewer", "--api", bad])
        assert r.exit_code == 2 and "is not an http(s) URL" in r.output, (bad, r.output)


def test_a_figure_panel_with_nothing_to_plot_says_so(monkeypatch, tmp_path):
    """A plan without fingers (a capsule sliding alone) had drawn the finger panel as empty
    axes from 0 to 1, with no word."""
    import matplotlib.pyplot as plt

    from web.figure import render_figure

    result = make_result()
    result.trajectory.contacts = [c for c in result.trajectory.contacts if c.kind != "finger"]
    kept = []
    monkeypatch.setattr(plt, "close", kept.append)
    render_figure(result, tmp_path / "f.png", frames=2, dpi=60)
    said = {ax.get_title(): [t.get_text() for t in ax.texts] for ax in kept[0].axes}
    assert said["Finger normal forces [N]"] == ["none in this plan"], said


def test_figure_help_gives_the_bounds_it_checks():
    from web.figure import MAX_DPI, MAX_FRAMES, MIN_DPI

    r = CliRunner(env={"COLUMNS": "200"}).invoke(cli, ["figure", "--help"])
    assert r.exit_code == 0
    said = " ".join(r.output.split())
    assert f"Filmstrip snapshots, 1-{MAX_FRAMES}." in said and f"{MIN_DPI}-{MAX_DPI}." in said
