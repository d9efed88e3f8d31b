"""Official weights by name (vg3s.vfm.hub): the real download code against a loopback server.

Plain URLs and the Hugging Face endpoints (``HF_ENDPOINT`` pointed at the loopback server, which answers
``hf_hub_download``'s HEAD / GET calls) are served by ``hub_helpers.LoopbackServer`` on 127.0.0.1; nothing
else is contacted.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from hub_helpers import COMMIT, LoopbackServer

import vg3s
from vg3s.errors import CheckpointError, ConfigError
from vg3s.vfm import hub, hub_cli

PAYLOAD = bytes(range(256)) * 1024  # 256 KiB


@pytest.fixture
def srv(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """A loopback server, with vg3s's and Hugging Face's caches in ``tmp_path`` and ``HF_ENDPOINT`` on it."""
    monkeypatch.setenv("VG3S_CACHE_DIR", str(tmp_path / "vg3s"))
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    for k in ("HF_HUB_CACHE", "HF_TOKEN", "HF_HUB_OFFLINE", "VG3S_OFFLINE", "VG3S_WEIGHTS_MIRROR"):
        monkeypatch.delenv(k, raising=False)
    with LoopbackServer() as server:
        monkeypatch.setenv("HF_ENDPOINT", server.url)
        yield server


def _leftovers(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.name.endswith((".partial", ".incomplete"))]


# --------------------------------------------------------------------------- plain URLs


def test_url_download_progress_cache_and_lock(srv: LoopbackServer, capfd: pytest.CaptureFixture[str],
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TQDM_POSITION", "-1")  # huggingface_hub's switch: a progress bar although stderr is no tty
    srv.behaviour.files["/models/w.pth"] = PAYLOAD
    url = srv.url + "/models/w.pth?Signature=abc"  # the query string is not part of the cached name
    path = hub.fetch(url)
    assert path.read_bytes() == PAYLOAD
    assert path == hub.weights_dir() / "url" / f"127.0.0.1_{srv.url.rsplit(':', 1)[1]}" / "models" / "w.pth"
    assert "w.pth" in capfd.readouterr().err  # the progress bar names the file
    entry = hub.lock_entries()[url.split("?")[0]]
    assert entry["sha256"] == hashlib.sha256(PAYLOAD).hexdigest() and entry["size"] == len(PAYLOAD)
    assert hub.fetch(url) == path and len(srv.gets("/models/w.pth")) == 1  # cached: no second download


@pytest.fixture
def fast_retries(monkeypatch: pytest.MonkeyPatch) -> None:
    """huggingface_hub writes in 10 MB chunks (a cut loses the unwritten one): 4 KiB ones for the small files here;
    and no 1 s pause before each retry."""
    import huggingface_hub.file_download as fd
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "DOWNLOAD_CHUNK_SIZE", 4096)
    monkeypatch.setattr(fd.time, "sleep", lambda s: None)


def test_url_cut_mid_file_resumes(srv: LoopbackServer, fast_retries: None) -> None:
    srv.behaviour.files["/w.pth"] = PAYLOAD
    srv.behaviour.cut_once.add("/w.pth")
    path = hub.fetch(srv.url + "/w.pth")
    assert path.read_bytes() == PAYLOAD
    ranges = srv.gets("/w.pth")
    assert ranges[0] is None and ranges[1] == f"bytes={len(PAYLOAD) // 2}-"  # resumed where the cut left it
    assert not _leftovers(hub.weights_dir())


def test_url_cut_every_time_leaves_nothing(srv: LoopbackServer, fast_retries: None) -> None:
    srv.behaviour.files["/w.pth"] = PAYLOAD
    srv.behaviour.cut_always.add("/w.pth")
    with pytest.raises(CheckpointError, match="nothing partial was kept"):
        hub.fetch(srv.url + "/w.pth")
    assert hub.cached_path(srv.url + "/w.pth") is None and not _leftovers(hub.weights_dir())
    srv.behaviour.cut_always.clear()  # the next attempt starts again and succeeds
    assert hub.fetch(srv.url + "/w.pth").read_bytes() == PAYLOAD


def test_url_hash_in_name_mismatch_is_moved_aside(srv: LoopbackServer) -> None:
    srv.behaviour.files["/resnet-deadbeef.pth"] = PAYLOAD
    with pytest.raises(CheckpointError, match="moved aside") as e:
        hub.fetch(srv.url + "/resnet-deadbeef.pth")
    assert "deadbeef" in str(e.value)
    dest = hub._url_path(srv.url + "/resnet-deadbeef.pth")
    assert not dest.exists() and dest.with_name(dest.name + ".sha256-mismatch").read_bytes() == PAYLOAD
    good = hashlib.sha256(PAYLOAD).hexdigest()[:8]
    srv.behaviour.files[f"/resnet-{good}.pth"] = PAYLOAD  # a correct prefix passes
    assert hub.fetch(srv.url + f"/resnet-{good}.pth").read_bytes() == PAYLOAD


def test_replaced_file_is_caught_by_the_lock(srv: LoopbackServer) -> None:
    srv.behaviour.files["/w.pth"] = PAYLOAD
    path = hub.fetch(srv.url + "/w.pth")
    path.write_bytes(PAYLOAD[::-1])  # silently replaced
    with pytest.raises(CheckpointError, match="recorded when it was first verified"):
        hub.fetch(srv.url + "/w.pth")
    assert not path.exists()  # moved aside, never loaded
    assert hub.fetch(srv.url + "/w.pth").read_bytes() == PAYLOAD and len(srv.gets("/w.pth")) == 2


@pytest.mark.parametrize("status", [401, 403])
def test_url_refused_names_licence_and_token(srv: LoopbackServer, status: int) -> None:
    srv.behaviour.status["/gated.pth"] = status
    with pytest.raises(CheckpointError, match=f"HTTP {status}") as e:
        hub.fetch(srv.url + "/gated.pth", page="https://example.org/licence")
    assert "https://example.org/licence" in str(e.value) and "HF_TOKEN" in str(e.value)
    assert not _leftovers(hub.weights_dir())


def test_url_404_lists_official_files(srv: LoopbackServer) -> None:
    with pytest.raises(CheckpointError, match="HTTP 404") as e:
        hub.fetch(srv.url + "/nope.pth")
    assert "dinov2_vitl14_reg4_pretrain.pth" in str(e.value)


def test_offline_names_file_and_command(srv: LoopbackServer, monkeypatch: pytest.MonkeyPatch) -> None:
    srv.behaviour.files["/w.pth"] = PAYLOAD
    monkeypatch.setenv("VG3S_OFFLINE", "1")
    with pytest.raises(CheckpointError, match="offline") as e:
        hub.fetch(srv.url + "/w.pth", name="dinov2/vits14")
    assert "w.pth" in str(e.value) and "python -m vg3s weights download dinov2/vits14" in str(e.value)
    assert srv.gets("/w.pth") == []
    monkeypatch.delenv("VG3S_OFFLINE")
    path = hub.fetch(srv.url + "/w.pth")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")  # cached: offline is fine
    assert hub.fetch(srv.url + "/w.pth") == path


_CONCURRENT = textwrap.dedent("""
    import logging, pathlib, sys, time
    from vg3s.vfm import hub
    logging.basicConfig(level=logging.INFO)
    pathlib.Path(sys.argv[2]).touch()
    go = pathlib.Path(sys.argv[3])
    while not go.exists():
        time.sleep(0.01)
    print(hub.fetch(sys.argv[1]))
""")


def test_two_processes_download_once(srv: LoopbackServer, tmp_path: Path) -> None:
    srv.behaviour.files["/big.pth"] = PAYLOAD
    srv.behaviour.delay_s = 0.02  # ~1.3 s for the whole file: the second process arrives while it downloads
    go = tmp_path / "go"
    procs = [subprocess.Popen([sys.executable, "-c", _CONCURRENT, srv.url + "/big.pth", str(tmp_path / f"r{i}"),
                               str(go)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    try:
        for i in range(2):
            for _ in range(3000):
                if (tmp_path / f"r{i}").exists() or procs[i].poll() is not None:
                    break
                subprocess.run(["sleep", "0.01"])
        go.touch()
        outs = [p.communicate(timeout=60) for p in procs]
    finally:
        for p in procs:
            p.kill()
    assert all(p.returncode == 0 for p in procs), outs
    paths = {o.strip() for o, _ in outs}
    assert len(paths) == 1 and Path(paths.pop()).read_bytes() == PAYLOAD
    assert len(srv.gets("/big.pth")) == 1  # one downloaded, the other waited for it
    assert any("waiting for another process" in err for _, err in outs)


_DISK_FULL = textwrap.dedent("""
    import resource, signal, sys
    from vg3s.errors import CheckpointError
    from vg3s.vfm import hub
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit then fails with EFBIG
    resource.setrlimit(resource.RLIMIT_FSIZE, (65536, 65536))
    try:
        hub.fetch(sys.argv[1])
    except CheckpointError as e:
        print(e)
        sys.exit(3)
""")


def test_disk_full_leaves_no_partial_file(srv: LoopbackServer) -> None:
    srv.behaviour.files["/w.pth"] = PAYLOAD
    r = subprocess.run([sys.executable, "-c", _DISK_FULL, srv.url + "/w.pth"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 3, r.stderr
    assert "free some space" in r.stdout and "nothing partial was kept" in r.stdout
    assert hub.cached_path(srv.url + "/w.pth") is None and not _leftovers(hub.weights_dir())


# --------------------------------------------------------------------------- Hugging Face


def test_hf_download_cache_and_offline(srv: LoopbackServer, monkeypatch: pytest.MonkeyPatch) -> None:
    srv.behaviour.hf[("org/repo", "w.safetensors")] = PAYLOAD
    path = hub.fetch("hf://org/repo/w.safetensors")
    assert path.read_bytes() == PAYLOAD
    assert path.parts[-3:] == ("snapshots", COMMIT, "w.safetensors")
    assert path.resolve().name == hashlib.sha256(PAYLOAD).hexdigest()  # hf_hub_download's blob, named by sha256
    assert hub.lock_entries()[f"hf://org/repo@{COMMIT}/w.safetensors"]["size"] == len(PAYLOAD)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    n = len(srv.behaviour.gets)
    assert hub.fetch("hf://org/repo/w.safetensors") == path and len(srv.behaviour.gets) == n
    assert hub.cached_path("hf://org/repo/w.safetensors") == path


def test_hf_offline_not_cached(srv: LoopbackServer, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("VG3S_OFFLINE", "1")
    with pytest.raises(CheckpointError, match="python -m vg3s weights download vggt") as e:
        hub.fetch("hf://facebook/VGGT-1B/model.pt", name="vggt")
    assert "model.pt of facebook/VGGT-1B" in str(e.value) and srv.behaviour.gets == []


def test_hf_cut_mid_file_resumes(srv: LoopbackServer, fast_retries: None) -> None:
    srv.behaviour.hf[("org/repo", "w.pt")] = PAYLOAD
    srv.behaviour.cut_once.add("/org/repo/resolve/main/w.pt")
    assert hub.fetch("hf://org/repo/w.pt").read_bytes() == PAYLOAD
    assert srv.gets("/org/repo/resolve/main/w.pt")[1] == f"bytes={len(PAYLOAD) // 2}-"
    assert not _leftovers(Path(os.environ["HF_HOME"]))


def test_hf_gated_names_licence_and_token(srv: LoopbackServer) -> None:
    srv.behaviour.hf[("facebook/VGGT-1B-Commercial", "model.pt")] = PAYLOAD
    srv.behaviour.gated.add("facebook/VGGT-1B-Commercial")
    with pytest.raises(CheckpointError, match="HF_TOKEN") as e:
        hub.fetch("hf://facebook/VGGT-1B-Commercial/model.pt")
    assert "https://huggingface.co/facebook/VGGT-1B-Commercial" in str(e.value) and "HTTP 403" in str(e.value)


def test_hf_missing_file_lists_the_repo(srv: LoopbackServer) -> None:
    srv.behaviour.hf[("RainyNight/DVGT-1", "dvgt1_release.pt")] = PAYLOAD
    with pytest.raises(CheckpointError, match="has no file 'dvgt1.pt'; it has: dvgt1_release.pt"):
        hub.fetch("hf://RainyNight/DVGT-1/dvgt1.pt")
    with pytest.raises(CheckpointError, match="not found"):
        hub.fetch("hf://nobody/nothing/model.pt")


def test_hf_wrong_sha256_is_moved_aside(srv: LoopbackServer) -> None:
    srv.behaviour.hf[("org/repo", "w.pt")] = PAYLOAD
    srv.behaviour.wrong_etag.add(("org/repo", "w.pt"))
    with pytest.raises(CheckpointError, match="moved aside"):
        hub.fetch("hf://org/repo/w.pt")
    blobs = list((Path(os.environ["HF_HOME"]) / "hub" / "models--org--repo" / "blobs").iterdir())
    assert [b.name.endswith(".sha256-mismatch") for b in blobs] == [True]


def test_parse_hf_and_bad_addresses() -> None:
    assert hub.parse_hf("hf://facebook/VGGT-1B@abc/sub/model.pt") == ("facebook/VGGT-1B", "abc", "sub/model.pt")
    assert hub.parse_hf("hf://facebook/dinov2-small") == ("facebook/dinov2-small", None, "model.safetensors")
    with pytest.raises(ConfigError, match="hf://ORG/REPO"):
        hub.parse_hf("hf://justone")


# --------------------------------------------------------------------------- vfm.weights=official


def _checkpoint_bytes(state: dict[str, torch.Tensor]) -> bytes:
    buf = io.BytesIO()
    torch.save(state, buf)
    return buf.getvalue()


def _official_as(monkeypatch: pytest.MonkeyPatch, family: str, official: str, variant: str) -> hub.Source:
    """Make the ``official`` source of ``family / official`` also the one of the small ``variant``."""
    src = dataclasses.replace(hub.SOURCES[(family, official)], variant=variant)
    monkeypatch.setitem(hub.SOURCES, (family, variant), src)
    return src


def test_official_end_to_end_through_hf_endpoint(srv: LoopbackServer, monkeypatch: pytest.MonkeyPatch) -> None:
    from vg3s.vfm.vggt import vggt_tiny

    torch.manual_seed(0)
    ref = vggt_tiny(compute_dtype="float32")
    state = {"aggregator." + k: v for k, v in ref.encoder.state_dict().items()} | {"camera_head.w": torch.zeros(2)}
    src = _official_as(monkeypatch, "vggt", "vggt-1b", "tiny")
    assert src.uri == "hf://facebook/VGGT-1B/model.pt"  # the real source; HF_ENDPOINT moves it to the loopback
    srv.behaviour.hf[("facebook/VGGT-1B", "model.pt")] = _checkpoint_bytes(state)
    vfm = vg3s.create_vfm("vggt", variant="tiny", weights="official", compute_dtype="float32")
    got = vfm.encoder.state_dict()
    assert all(torch.equal(got[k], v) for k, v in ref.encoder.state_dict().items())


def test_official_end_to_end_through_mirror_and_cli(srv: LoopbackServer, monkeypatch: pytest.MonkeyPatch,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    from vg3s.vfm.dinov2 import dinov2_tiny

    torch.manual_seed(1)
    ref = dinov2_tiny(compute_dtype="float32")
    src = _official_as(monkeypatch, "dinov2", "vits14_reg", "tiny")
    srv.behaviour.files["/dinov2/dinov2_vits14/dinov2_vits14_reg4_pretrain.pth"] = \
        _checkpoint_bytes(ref.encoder.state_dict())
    monkeypatch.setenv("VG3S_WEIGHTS_MIRROR", srv.url)
    assert hub_cli.main(["download", "dinov2/tiny"]) == 0
    assert "dinov2/tiny: " in capsys.readouterr().out
    assert hub.cached_path(src.uri) is not None  # cached under the official address, not the mirror's
    monkeypatch.setenv("VG3S_OFFLINE", "1")  # the job itself needs no network
    vfm = vg3s.create_vfm("dinov2", variant="tiny", weights="official", compute_dtype="float32")
    assert all(torch.equal(vfm.encoder.state_dict()[k], v) for k, v in ref.encoder.state_dict().items())
    hub_cli.main(["list"])
    out = capsys.readouterr().out
    row = next(line for line in out.splitlines() if line.startswith("dinov2/tiny "))
    assert "cached, verified" in row
    for family in ("vggt/", "dggt/", "dvgt/", "dinov2/", "dinov3/", "resnet101/"):
        assert f"\n{family}" in out


def test_official_errors() -> None:
    with pytest.raises(ConfigError, match="official variants: vggt-1b"):
        hub.source_for("vggt", "tiny")
    with pytest.raises(ConfigError, match="ai.meta.com") as e:
        hub.source_for("dinov3", "vitl16")
    assert "hf://facebook/dinov3-vitl16-pretrain-lvd1689m/model.safetensors" in str(e.value)
    assert "dinov3_vitl16_pretrain_lvd1689m-8aa4cbdd.pth" in str(e.value)
    with pytest.raises(ConfigError, match="weights download nosuch"):
        hub_cli.main(["download", "nosuch"])
    for family, variant in hub.SOURCES:  # every official variant is one vg3s builds
        module = __import__(f"vg3s.vfm.{'resnet' if family == 'resnet101' else family}", fromlist=["VARIANTS"])
        assert variant in module.VARIANTS, (family, variant)
