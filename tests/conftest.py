import os
from pathlib import Path

import pytest

SHARED_DATA = Path(os.environ.get("FLOWMOTION_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real sequences not available: {SHARED_DATA} does not exist (a user's clone; CI has them)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def synth_clips(tmp_path_factory):
    """Short synthetic clips (rendered once per session) in the ../shared/data layout."""
    from flowmotion.synth import render_scene, write_scene

    root = tmp_path_factory.mktemp("synth")
    out = {}
    for name, n in (("corridor", 16), ("pan", 12), ("drone", 12)):
        clip = render_scene(name, n_frames=n, size=(320, 240))
        out[name] = write_scene(clip, root / name)
        out[name]["clip"] = clip
    return out
