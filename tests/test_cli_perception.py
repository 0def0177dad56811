"""`capa ingest` and `capa detect IMAGE_OR_VIDEO` as a user runs them, on the stub backend."""

import json

import pytest


@pytest.fixture
def walkthrough(cli, tmp_path, monkeypatch):
    for var in ("CAPA_VISION_URL", "CAPA_TEXT_URL", "CAPA_VISION_BACKEND", "CAPA_TEXT_BACKEND"):
        monkeypatch.delenv(var, raising=False)
    videos, stills = tmp_path / "videos", tmp_path / "stills"
    result = cli("kb", "synth-videos", str(videos), "--tasks", "4", "--clips", "2", "--stills", str(stills))
    assert result.exit_code == 0, result.stderr
    return videos, stills


def test_the_readme_walkthrough(cli, walkthrough):
    videos, stills = walkthrough
    first = cli("ingest", str(videos))
    assert first.exit_code == 0, first.stderr
    assert first.stderr.count("offline stub backend") == 1  # said once
    assert "done" in first.stdout
    data = json.loads(cli("ingest", str(videos), "--json").stdout)
    assert (data["clips"], data["skipped"], data["done"]) == (8, 8, 0)
    assert cli("kb", "build", "--from-observations", "--no-policy").exit_code == 0
    found = json.loads(cli("detect", *map(str, sorted(stills.iterdir())), "--json").stdout)
    tasks = [(d["source"].rsplit("/", 1)[1], d["task"], d["decision"]) for d in found["detections"]]
    assert tasks == [
        ("cleaning.jpg", "cleaning", "known"),
        ("drinking.jpg", "drinking", "known"),
        ("sitting-down.jpg", "sitting down", "known"),
        ("walking.jpg", "walking", "known"),
    ]


def test_detect_a_video_gives_a_row_per_keyframe(cli, walkthrough):
    videos, _ = walkthrough
    cli("ingest", str(videos))
    cli("kb", "build", "--from-observations", "--no-policy")
    result = cli("detect", str(videos / "walking" / "clip-01.mp4"), "--explain")
    assert result.exit_code == 0
    assert result.stdout.count("clip-01.mp4:") == 3 and "walking" in result.stdout


def test_a_corrupt_file_is_one_warning_line_and_the_rest_is_ingested(cli, walkthrough):
    videos, _ = walkthrough
    (videos / "drinking" / "broken.mp4").write_bytes(b"not a video at all" * 100)
    result = cli("ingest", str(videos), "--json")
    assert result.exit_code == 1  # a run with a failed file is not a success, for a script to see
    warnings = [line for line in result.stderr.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and "broken.mp4" in warnings[0]
    assert result.stderr.strip().splitlines()[-1].startswith("error: 1 of 9 files failed")
    data = json.loads(result.stdout)
    assert (data["done"], data["failed"]) == (8, 1)
    again = cli("ingest", str(videos), "--keep-going")  # today's behaviour, asked for: exit 0
    assert again.exit_code == 0 and "broken.mp4" in again.stderr
    strict = cli("ingest", str(videos), "--strict")
    assert strict.exit_code == 1 and "error:" in strict.stderr and "Traceback" not in strict.stderr


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["ingest", "nowhere/"], "no such file or folder"),
        (["ingest", "x", "--label", "a", "--unlabelled"], "exclude each other"),
        (["ingest", "x", "--vision-backend", "magic"], "--vision-backend: unknown backend 'magic'; choose from ollama"),
        (["ingest", "x", "--detector", "fancy"], "--detector must be one of"),
        (["detect", "x.jpg", "-k", "cup"], "exactly one of"),
    ],
)
def test_bad_perception_input_is_one_line(cli, args, fragment):
    result = cli(*args)
    assert result.exit_code == 2, result.stderr
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("error:") and fragment in line


def test_prompt_file_overrides_and_is_checked(cli, walkthrough, tmp_path):
    videos, _ = walkthrough
    bad = tmp_path / "p.toml"
    bad.write_text('text = "no placeholder"\n')
    result = cli("ingest", str(videos), "--prompt-file", str(bad))
    assert result.exit_code == 2 and "{description}" in result.stderr
    good = tmp_path / "q.toml"
    good.write_text('vision = "Say what you see."\n')
    assert cli("ingest", str(videos / "drinking"), "--prompt-file", str(good)).exit_code == 0


@pytest.mark.parametrize("command", ["ingest", "detect", "adapt", "serve"])
def test_every_command_that_looks_at_frames_has_the_same_perception_options(command):
    """Typer has no option groups: each command lists the aliases itself; this keeps them alike."""
    import importlib
    import inspect

    from capa.commands import perception as opts

    reference = inspect.signature(importlib.import_module("capa.commands.ingest").ingest, eval_str=True).parameters
    params = inspect.signature(
        getattr(importlib.import_module(f"capa.commands.{command}"), command), eval_str=True
    ).parameters
    for name in opts.PARAMS:
        assert name in params, f"{command} lacks --{name.replace('_', '-')}"
        assert params[name].default == reference[name].default, name
        assert params[name].annotation == reference[name].annotation, name
