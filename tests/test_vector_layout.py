"""The flat vectors' layouts: declared once, the index constants generated from them, never stale."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from motoekf import vector_layout
from motoekf.vector_layout import VectorLayout


def test_every_generated_block_of_the_package_is_fresh():
    """A layout edited without regenerating its constants fails here (and at import)."""
    files = vector_layout.layout_files()
    assert len(files) >= 1
    assert vector_layout.stale_files(files) == [], "run: python -m motoekf.vector_layout --write"


def test_the_generator_says_fresh_with_exit_0():
    done = subprocess.run([sys.executable, "-m", "motoekf.vector_layout"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr


def test_arrays_and_a_covariance_get_their_indices():
    layout = VectorLayout("S_", "N", "s", """
        roll,pitch   rad    attitude
        hits         count  how many
        ring[4]      s      four times
        p[2]         cov    roll and pitch covariance
        on           flag   a switch
    """)
    assert layout.constants() == {"S_ROLL": 0, "S_PITCH": 1, "S_HITS": 2, "S_RING": 3, "S_P00": 7, "S_P01": 8,
                                  "S_P11": 9, "S_ON": 10, "N": 11}
    assert layout.by_name["hits"].kind is int and layout.by_name["on"].kind is bool
    assert layout.by_name["roll"].kind is float
    with pytest.raises(ValueError, match="array"):
        layout.slot("ring")


@pytest.mark.parametrize("table, reason", [
    ("roll rad", "not 'names unit description'"),
    ("roll rad a\nroll rad b", "declared twice"),
    ("a,b[2] s two arrays", "an array is one name"),
    ("p[3] cov too big", "cov needs"),
    ("Roll rad capitals", "not 'names unit description'"),
])
def test_a_bad_table_is_refused_with_its_line(table, reason):
    with pytest.raises(ValueError, match=reason):
        VectorLayout("X_", "X_SIZE", "s", table)


def test_stale_constants_are_refused_at_import(tmp_path):
    source = textwrap.dedent('''
        from motoekf.vector_layout import VectorLayout

        L = VectorLayout("Z_", "Z_SIZE", "s", """
            a,b   s   two times
            c     m   a length
        """)
        # generated from L by `python -m motoekf.vector_layout --write`: edit L, not these lines
        (Z_A, Z_B) = range(2)
        Z_SIZE = 2
        # end of generated L
        L.verify(globals())
    ''')
    path = tmp_path / "stale_module.py"
    path.write_text(source, encoding="utf-8")
    with pytest.raises(ImportError, match="differ from their layout"):
        exec(compile(source, str(path), "exec"), {"__name__": "stale_module"})
    assert vector_layout.stale_files([path]) == [path]
    assert vector_layout.main([str(path)]) == 65  # EX_DATAERR: stale, nothing written
    assert path.read_text(encoding="utf-8") == source
    assert vector_layout.main(["--write", str(path)]) == 0
    fresh = path.read_text(encoding="utf-8")
    assert "(Z_A, Z_B, Z_C) = range(3)\nZ_SIZE = 3\n" in fresh
    namespace: dict = {"__name__": "stale_module"}
    exec(compile(fresh, str(path), "exec"), namespace)  # verify passes now
    assert namespace["Z_C"] == 2


names = st.from_regex(r"[a-z][a-z0-9_]{0,12}", fullmatch=True)
rows = st.lists(st.tuples(st.lists(names, min_size=1, max_size=4), st.integers(1, 5),
                          st.sampled_from(["s", "rad", "flag", "count", "m/s^2"])), min_size=1, max_size=12)


@settings(max_examples=200, deadline=None)
@given(rows)
def test_generated_lines_define_exactly_the_layout(rows):
    """Any table: the generated lines, run, define every field's index and the size, contiguous and in order,
    each line within the line length."""
    lines, seen = [], set()
    for group, n, unit in rows:
        group = [g for g in dict.fromkeys(group) if g not in seen]
        if not group:
            continue
        seen.update(group)
        lines.append(f"{','.join(group[:1] if n > 1 else group)}{f'[{n}]' if n > 1 else ''} {unit} generated")
    layout = VectorLayout("G_", "G_SIZE", "s", "\n".join(lines))
    generated = layout.generated_lines("G")
    assert all(len(line) <= vector_layout.LINE_LENGTH for line in generated)
    namespace: dict = {}
    exec("\n".join(generated), namespace)
    namespace.pop("__builtins__")
    assert namespace == layout.constants()
    ends = [f.index + f.length for f in layout.fields]
    assert [f.index for f in layout.fields] == [0, *ends[:-1]]
    assert namespace["G_SIZE"] == ends[-1]


def test_the_pipeline_binds_every_declared_object_with_its_declared_sizes():
    """PIPELINE_BINDINGS names every object of PIPELINE_OBJECTS, in its order, and each bound vector has the size
    its own layout declares (a wheel encoder's state is longer: its ring follows the fixed part)."""
    from motoekf import attitude_pipeline_step as pipe
    from motoekf.attitude_pipeline import PIPELINE_BINDINGS, AttitudePipeline
    from motoekf.bus import sample_assembler as assembler
    from motoekf.config import DEFAULT_CONFIG, load_config
    from motoekf.estimation import attitude_bias_ekf_step as bias
    from motoekf.estimation import attitude_ekf_step as paper
    from motoekf.estimation import (
        correction_monitor,
        frequency_separation,
        gyro_bias,
        innovation_monitor,
        input_integrity,
        wheel_speed,
    )

    assert list(PIPELINE_BINDINGS) == [f.name for f in pipe.PIPELINE_OBJECTS.fields]
    layouts = {
        "pipe": (pipe.PIPE_STATE, pipe.PIPE_PRM), "ekf": (paper.STATE, paper.PRM), "bekf": (bias.STATE, bias.PRM),
        "bekf_aux": (bias.AUX, None), "monitor": (innovation_monitor.STATE, innovation_monitor.PRM),
        "corrections": (correction_monitor.STATE, correction_monitor.PRM),
        "integrity": (input_integrity.STATE, input_integrity.PRM), "gyro_bias": (gyro_bias.STATE, gyro_bias.PRM),
        "baseline": (frequency_separation.STATE, frequency_separation.PRM),
        "assembler": (assembler.ASSEMBLER_STATE, assembler.ASSEMBLER_PRM),
        "front": (wheel_speed.ENCODER_STATE, wheel_speed.WHEEL_PRM),
        "rear": (wheel_speed.ENCODER_STATE, wheel_speed.WHEEL_PRM),
        "vehicle": (wheel_speed.VEHICLE_STATE, wheel_speed.VEHICLE_PRM),
    }
    pipeline = AttitudePipeline(load_config(DEFAULT_CONFIG))
    for f, state, constants in zip(pipe.PIPELINE_OBJECTS.fields, pipeline.state_vectors, pipeline.constant_vectors,
                                   strict=True):
        state_layout, prm_layout = layouts[f.name]
        if f.name in ("front", "rear"):
            assert len(state) >= state_layout.size, f.name
        else:
            assert len(state) == state_layout.size, f.name
        assert len(constants) == (prm_layout.size if prm_layout else 0), f.name
