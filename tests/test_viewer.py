"""The browser viewer (ponymitsuba.viewer) in headless Chromium: it loads a .glb from a local http server, lists
the motions and plays them (two animation times give two different, non-blank screenshots)."""

import functools
import http.server
import shutil
import subprocess
import threading

import numpy as np
import pytest
import torch

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
         "--hide-scrollbars", "--mute-audio", "--no-first-run", "--window-size=480,360", "--virtual-time-budget=6000"]


def _chromium(*args, timeout: float = 90.0) -> subprocess.CompletedProcess:
    return subprocess.run([CHROMIUM, *FLAGS, *args], capture_output=True, text=True, timeout=timeout)


def _animal_glb(path):
    """A small .glb: the built-in animal (not cleaned: fast), rigged, with two 6-frame gait motions."""
    from ponymitsuba.data.gaits import GaitParams, generate_motion
    from ponymitsuba.io.gltf import MotionClip, SkinnedMesh, write_glb
    from ponymitsuba.mesh.normalise import normalise
    from ponymitsuba.mesh.procedural import make_quadruped
    from ponymitsuba.rig.skeleton import build_skeleton
    from ponymitsuba.rig.skinning import skinning_weights

    mesh, _ = normalise(make_quadruped(seed=0), up="+y", forward="+z")
    skeleton = build_skeleton(mesh.vertices)
    weights = skinning_weights(torch.as_tensor(mesh.vertices), skeleton.joints, skeleton, None, "public").numpy()
    clips = []
    for gait in ("gallop", "jump"):
        m = generate_motion(GaitParams(gait), 6, skeleton)
        clips.append(MotionClip(gait, m.rotations.numpy(), m.root_rotation.numpy(), m.root_translation.numpy(), 10.0))
    return write_glb(path, SkinnedMesh(mesh.vertices, mesh.faces, skeleton, weights), clips)


@pytest.fixture
def served(tmp_path):
    """(base URL, folder) of a local http server on the folder holding viewer.html and animal.glb."""
    from ponymitsuba.viewer import write_viewer

    glb = _animal_glb(tmp_path / "animal.glb")
    write_viewer({"animal": glb}, tmp_path)
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(tmp_path))
    handler.log_message = lambda *a, **k: None
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}", tmp_path
    finally:
        server.shutdown()
        server.server_close()


def test_viewer_page_ships_its_script_and_licence(tmp_path):
    from ponymitsuba.viewer import STATIC, write_viewer

    glb = _animal_glb(tmp_path / "a b.glb")
    page = write_viewer([glb], tmp_path / "site" / "index.html")
    text = page.read_text()
    assert 'src="viewer_files/ponymitsuba-viewer.min.js"' in text and "../a%20b.glb" in text
    assert "http://" not in text and "https://" not in text  # nothing from the network
    assert (page.parent / "viewer_files" / "LICENSE.three.txt").read_text().startswith("The MIT License")
    assert (STATIC / "ponymitsuba-viewer.min.js").stat().st_size > 100_000
    one = write_viewer({"animal": glb}, tmp_path / "one.html", embed=True).read_text()
    assert "data:model/gltf-binary;base64," in one and "viewer_files" not in one


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium on PATH (scripts/setup.sh installs Debian's chromium)")
def test_viewer_loads_and_plays_in_headless_chromium(served):
    base, folder = served
    dom = _chromium("--dump-dom", f"{base}/viewer.html#t=0")
    assert dom.returncode == 0, dom.stderr[-2000:]
    assert 'data-state="ready"' in dom.stdout, dom.stdout[-2000:]
    assert '<option value="0">gallop</option>' in dom.stdout and '<option value="1">jump</option>' in dom.stdout
    shots = []
    for name, hash_ in (("t0", "motion=0&t=0"), ("t1", "motion=0&t=0.3")):
        png = folder / f"{name}.png"
        run = _chromium(f"--screenshot={png}", f"{base}/viewer.html#{hash_}")
        assert run.returncode == 0 and png.is_file(), run.stderr[-2000:]
        from PIL import Image

        shots.append(np.asarray(Image.open(png).convert("RGB"), dtype=np.float64)[40:])  # below the control bar
    for shot in shots:
        background = np.median(shot.reshape(-1, 3), 0)
        animal = (np.abs(shot - background).sum(-1) > 60).mean()
        assert shot.std() > 5 and animal > 0.02, (shot.std(), animal)  # not blank: the animal covers part of the view
    changed = (np.abs(shots[0] - shots[1]).sum(-1) > 30).mean()
    assert changed > 0.005, changed  # the animation moved the animal
