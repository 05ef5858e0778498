"""A DBC like a whole vehicle's: the motoekf messages plus thousands of others (reload tests)."""

from __future__ import annotations

from pathlib import Path

from motoekf.config import REPO_ROOT


def write_big_dbc(path: Path, n_messages: int) -> Path:
    """dbc/motoekf.dbc plus n_messages extended-ID messages of four 16-bit signals each."""
    text = (REPO_ROOT / "dbc" / "motoekf.dbc").read_text()
    head, sep, tail = text.partition("\nCM_ ")
    extra = []
    for k in range(n_messages):
        frame_id = 0x1000 + k
        extra.append(f"BO_ {frame_id | 0x80000000} OTHER_{k}: 8 LOGGER\n"
                     + "".join(f" SG_ S{k}_{j} : {16 * j}|16@1+ (0.1,0) [0|6553.5] \"\" MOTOEKF\n" for j in range(4))
                     + "\n")
    path.write_text(head.rstrip("\n") + "\n\n" + "".join(extra) + sep + tail)
    return path
