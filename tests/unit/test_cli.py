"""The CLI's edges (one error boundary, validated config) and the session defaults."""

import json
import time

import pytest

from lumenpose.fusion.config import FusionConfig
from lumenpose.sensors.scenario import preset, simulate
from lumenpose.transport import codec
from lumenpose.transport.anchors import map_doc
from lumenpose.transport.cli import main
from lumenpose.transport.logs import McapLogWriter, read_log
from lumenpose.transport.session import RENDEZVOUS, open_session, session_configs


def _err_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err  # one line, never a traceback
    return err[0]


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["demo", "--duration", "0"], "--duration: a number > 0, got '0'"),
        (["simulate", "--duration", "-5"], "--duration: a number > 0"),
        (["simulate", "--speed", "0"], "--speed: a number > 0"),
        (["simulate", "--agent", "a/b"], "--agent: a word without"),
        (["fuse", "--bogus"], "unrecognized arguments: --bogus"),
        (["smooth", "/nonexistent/run.mcap"], "/nonexistent/run.mcap: No such file"),
        (["record", "/dev/null/x.mcap", "--max-s", "0.1"], "/dev/null"),
        (["relay", "--zenoh-config", "/nonexistent.json5"], "/nonexistent.json5: not a zenoh"),
        (["relay", "--listen", "tcp/192.0.2.1:1", "--max-s", "1"], "zenoh session: Can not"),
    ],
)
def test_bad_input_is_one_line_naming_it_and_exit_2(argv, says, capsys):
    assert main(argv) == 2
    line = _err_line(capsys)
    assert line.startswith("lumenpose") and says in line and " at /" not in line


def test_internal_error_exits_1_in_one_line_or_the_traceback(tmp_path, monkeypatch, capsys):
    import lumenpose.transport.smooth as smooth

    def broken(*a, **k):
        raise RuntimeError("a bug")

    monkeypatch.setattr(smooth, "smooth_log", broken)
    assert main(["smooth", str(tmp_path / "x.mcap")]) == 1
    assert "internal error: RuntimeError: a bug (-v for the traceback)" in _err_line(capsys)
    assert main(["smooth", str(tmp_path / "x.mcap"), "-v"]) == 1
    assert "Traceback" in capsys.readouterr().err


def _toml(tmp_path, text: str) -> str:
    p = tmp_path / "c.toml"
    p.write_text(text)
    return str(p)


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ("speeed = 2.0\n", "unknown key 'speeed' (did you mean 'speed'?)"),
        ("no_multicast = false\n", "unknown key 'no_multicast'"),
        ('discover = "false"\n', "discover = 'false': must be true or false"),
        ("speed = true\n", "speed = True: must be a number"),
        ('speed = "fast"\n', "speed = 'fast': a number > 0"),
        ("duration = -5\n", "duration = -5: a number > 0"),
        ('sensor = "lidar"\n', "sensor = 'lidar': must be one of ccd, psd"),
        ("connect = 5\n", "connect = 5: must be a string or a list of strings"),
        ("[fusee]\nagent = 'a'\n", "[fusee] is not a command (did you mean 'fuse'?)"),
        ("[simulate]\nreorder_ms = 5.0\n", "unknown key 'reorder_ms'"),
        ("seed = 1\nspeed = = 2\n", "at line 2"),
    ],
)
def test_a_bad_config_file_is_refused_naming_the_key(tmp_path, capsys, text, says):
    assert main(["simulate", "--config", _toml(tmp_path, text), "--duration", "1"]) == 2
    line = _err_line(capsys)
    assert "c.toml" in line and says in line


def test_config_values_are_the_flags_own(tmp_path, monkeypatch):
    """``--config`` anywhere on the line; a string is one endpoint, not its characters; the
    command's table over the top-level keys; the command line over both."""
    import lumenpose.transport.publisher as publisher

    seen = {}
    monkeypatch.setattr(publisher, "run_simulated_publisher", lambda a: seen.update(vars(a)) or 0)
    cfg = _toml(
        tmp_path,
        'connect = "tcp/127.0.0.1:9"\ndiscover = true\nspeed = 2\n'
        '[simulate]\nspeed = 3.0\nlisten = ["tcp/127.0.0.1:8"]\n',
    )
    assert main(["simulate", "--seed", "4", "--config", cfg]) == 0
    assert seen["connect"] == ["tcp/127.0.0.1:9"] and seen["listen"] == ["tcp/127.0.0.1:8"]
    assert seen["discover"] is True and seen["speed"] == 3.0 and seen["seed"] == 4
    assert main(["--config", cfg, "simulate", "--speed", "5"]) == 0
    assert seen["speed"] == 5.0


def _log(path, prefix="p1", seconds=1.0):
    sc = simulate(preset("hover", "ccd", seconds), 2)
    doc = map_doc(FusionConfig.from_scenario(sc))
    with McapLogWriter(path, chunk_size=4096) as w:
        w.write(f"{prefix}/a1/anchors", codec.encode_json(codec.ANCHORS, doc), 1)
        for i, r in enumerate(sc.records):
            kind = {"ImuSample": "imu", "CcdDetection": "ccd"}[type(r).__name__]
            w.write(f"{prefix}/a1/{kind}", codec.encode(r), 2 + i)
    return sc


def test_an_agent_whose_log_ends_at_its_start_is_reported_and_the_others_smoothed(tmp_path):
    """A demo interrupted while one agent's publisher was still starting: its 0.1 s of
    records never start an EKF (a start-up window is 0.2 s); smoothing says so for it
    (NotConvergedError, in its report entry) and smooths the other."""
    from lumenpose.fusion.errors import NotConvergedError
    from lumenpose.fusion.graph import BatchEstimator
    from lumenpose.transport.smooth import smooth_log

    log = tmp_path / "run.mcap"
    sc = _log(log, seconds=1.5)
    short = [r for r in sc.records if r.t_s < 0.1]
    with pytest.raises(NotConvergedError, match=r"the EKF never started on these records"):
        BatchEstimator(FusionConfig.from_scenario(sc)).run(short)
    with McapLogWriter(tmp_path / "two.mcap", chunk_size=4096) as w:
        for topic, payload, t in read_log(log):
            w.write(topic, payload, t)
            if topic.endswith("anchors") or codec.decode(payload).t_s < 0.1:
                w.write(topic.replace("/a1/", "/a2/"), payload, t)
    rep = smooth_log(tmp_path / "two.mcap", tmp_path / "o", plot=False)
    assert "never started" in rep["agents"]["a2"]["error"]
    assert rep["agents"]["a1"]["states"] > 100 and "error" not in rep["agents"]["a1"]


def test_logs_say_what_they_are_and_what_was_lost(tmp_path, capsys):
    log = tmp_path / "run.mcap"
    sc = _log(log)
    whole = read_log(log)
    assert len(whole) == len(sc.records) + 1 and not whole.truncated
    assert whole.prefixes() == ["p1"]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(log.read_bytes()[: log.stat().st_size // 2])
    half = read_log(cut)
    assert half.truncated and 0 < half.bytes_lost < cut.stat().st_size
    assert 0 < len(half) < len(whole)

    (tmp_path / "notes.mcap").write_text("not a log")
    assert main(["smooth", str(tmp_path / "notes.mcap")]) == 2
    assert "notes.mcap: not an MCAP file" in _err_line(capsys)
    assert main(["smooth", str(log), "--prefix", "lumenpose", "--out", str(tmp_path)]) == 2
    assert "no agent under prefix 'lumenpose'; the log has ['p1']" in _err_line(capsys)
    assert main(["smooth", str(cut), "--no-plot", "--out", str(tmp_path / "o")]) == 0
    out, err = capsys.readouterr()
    rep = json.loads(out)
    assert rep["prefix"] == "p1" and rep["read"]["truncated"] and "a1" in rep["agents"]
    assert f"cut.mcap: truncated, {half.bytes_lost} bytes lost after {len(half)}" in err


def test_session_defaults_are_loopback_without_multicast(tmp_path):
    def get(conf, k):
        return json.loads(conf.get_json(k))

    hub, joiner = session_configs()  # the embedded default: the rendezvous, either side
    assert get(hub, "listen/endpoints") == [RENDEZVOUS] and get(hub, "connect/endpoints") == []
    assert get(joiner, "connect/endpoints") == [RENDEZVOUS]
    assert get(joiner, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    for c in (hub, joiner):
        assert get(c, "scouting/multicast/enabled") is False and get(c, "mode") == "peer"
    (c,) = session_configs(connect=["tcp/10.0.0.2:7447"])
    assert get(c, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    (c,) = session_configs("router")
    assert get(c, "listen/endpoints") == [RENDEZVOUS]
    (c,) = session_configs("client")
    assert get(c, "connect/endpoints") == [RENDEZVOUS]
    (c,) = session_configs(discover=True)
    assert get(c, "scouting/multicast/enabled") is True
    # a zenoh file is the base: what it sets stays, flags override it, defaults fill the rest
    z = tmp_path / "z.json5"
    z.write_text('{mode: "client", connect: {endpoints: ["tls/127.0.0.1:9"]},'
                 ' transport: {link: {tls: {enable_mtls: true}}}}')  # fmt: skip
    (c,) = session_configs(zenoh_config=str(z))
    assert get(c, "mode") == "client" and get(c, "connect/endpoints") == ["tls/127.0.0.1:9"]
    assert get(c, "transport/link/tls/enable_mtls") is True
    assert get(c, "scouting/multicast/enabled") is False
    (c,) = session_configs("peer", listen=["tcp/127.0.0.1:5"], zenoh_config=str(z))
    assert get(c, "mode") == "peer" and get(c, "listen/endpoints") == ["tcp/127.0.0.1:5"]


def test_processes_with_no_flags_meet_at_the_rendezvous():
    """Three default sessions: the first listens at the rendezvous, the others connect; they
    still talk to each other after the first one closes (gossip linked them directly)."""
    got: list[str] = []
    a, b, c = open_session(), open_session(), open_session()
    try:
        for s, name in ((b, "b"), (c, "c")):
            s.declare_subscriber("lp_test_rdv/**", lambda m, n=name: got.append(n))

        def arrives(src, want: set[str]) -> bool:
            got.clear()
            t_end = time.monotonic() + 30.0
            while time.monotonic() < t_end:
                src.put("lp_test_rdv/x", b"1")
                time.sleep(0.05)
                if want <= set(got):
                    return True
            return False

        assert arrives(a, {"b", "c"})
        a.close()
        assert arrives(b, {"c"})
    finally:
        for s in (a, b, c):
            if not s.is_closed():
                s.close()
