"""The frame packer (isptrack.messages.FramePacker) against its reference: msgpack of frame_dict,
joint_dict and segment_dict, byte for byte."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from isptrack import kernels
from isptrack import messages as msg
from isptrack.body import SEGMENTS, BodyModel

# the packer's numpy template assignments, and the compiled kernel that does the same (kernels.frame_fill)
COMPILED = [False, pytest.param(True, marks=pytest.mark.skipif(not kernels.ENABLED, reason="no compiled kernels"))]
INTS = [0, 1, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32, 2**40, 1_797_885_037_123_456_789]


def _frame(rng, S, J, contact, com, flags_max=64):
    floats = [rng.normal(size=(S, 4)), rng.normal(size=(S, 3)) * 3, rng.normal(size=(S, 3)) * 3,
              rng.normal(size=J), rng.normal(size=(J, 3))]
    for a in floats:          # the values floats take: NaN, infinities, signed zeros, huge and tiny
        flat = a.reshape(-1)
        k = rng.integers(0, flat.size, 3)
        flat[k] = rng.choice([np.nan, np.inf, -np.inf, -0.0, 0.0, 1e300, -5e-324], 3)
    q, pp, pd, angle, axis = floats
    return dict(q=q, p_prox=pp, p_dist=pd, valid=rng.random(S) < 0.8,
                flags=rng.integers(0, flags_max, S).astype(np.uint8), angle=angle, axis=axis,
                joint_valid=rng.random(J) < 0.8, limit=rng.random(J) < 0.3,
                contact=(rng.random(2) < 0.5) if contact else None,
                contact_conf=rng.random(2) if contact else None, com=rng.normal(size=3) if com else None)


def _ref(args, tick, t_ns, t_wall, f):
    subject, segs, joints, parent, child = args
    return msg.frame_dict(subject, tick, t_ns, t_wall, segs, joints, parent, child, f["q"], f["p_prox"],
                          f["p_dist"], f["valid"], f["flags"], f["angle"], f["axis"], f["joint_valid"], f["limit"],
                          f["contact"], f["contact_conf"], f["com"])


@pytest.mark.parametrize("compiled", COMPILED)
@pytest.mark.parametrize("contact,com", [(True, True), (False, False), (True, False), (False, True)])
def test_the_frame_packer_gives_msgpacks_bytes_and_cuts_the_per_key_messages_out(contact, com, compiled):
    body = BodyModel(list(SEGMENTS))
    segs = list(SEGMENTS)
    joints = [f"{segs[p]}-{segs[c]}" for p, c in zip(body.joint_parent, body.joint_child)]
    parent = [segs[p] for p in body.joint_parent]
    child = [segs[c] for c in body.joint_child]
    args = ("subject-\u00e9", segs, joints, parent, child)
    fp = msg.FramePacker(*args, contact=contact, com=com, compiled=compiled)
    assert fp.compiled == compiled
    used = []                                     # the kernel, where compiled, packs these frames itself
    if compiled:
        kernel = fp._fill_kernel
        fp._fill_kernel = lambda *a: used.append(1) or kernel(*a)
    rng = np.random.default_rng(7)
    for k in range(60):
        tick, t_ns, t_wall = INTS[k % len(INTS)], INTS[(k * 5 + 3) % len(INTS)], INTS[(k * 7 + 1) % len(INTS)]
        f = _frame(rng, len(segs), len(joints), contact, com)
        ref_d = _ref(args, tick, t_ns, t_wall, f)
        ref = msg.pack(ref_d)
        got = fp.pack(tick, t_ns, t_wall, **f)
        assert got == ref, k
        assert fp.joints(got, range(len(joints))) == [msg.pack(msg.joint_dict(ref_d, j)) for j in range(len(joints))]
        assert fp.segments(got, range(len(segs))) == [msg.pack(msg.segment_dict(ref_d, i)) for i in range(len(segs))]
        # a frame packed the general way (a replay's smoother) is cut the same
        assert fp.joints(ref, [3]) == [msg.pack(msg.joint_dict(ref_d, 3))]
        assert msgpack.unpackb(got, raw=False)["tick"] == tick
    assert len(used) == (60 if compiled else 0)


@pytest.mark.parametrize("compiled", COMPILED)
def test_a_frame_outside_the_layout_is_packed_the_general_way(compiled):
    segs = ["a", "b"]
    args = ("s", segs, ["a-b"], ["a"], ["b"])
    fp = msg.FramePacker(*args, contact=True, com=False, compiled=compiled)
    rng = np.random.default_rng(1)
    f = _frame(rng, 2, 1, True, False, flags_max=256)
    f["flags"][:] = [200, 3]                      # a flag byte past 127 packs in two bytes
    assert fp.pack(5, 6, 7, **f) == msg.pack(_ref(args, 5, 6, 7, f))
    f = _frame(rng, 2, 1, False, True)            # optional fields other than the packer's
    assert fp.pack(5, 6, 7, **f) == msg.pack(_ref(args, 5, 6, 7, f))
    args3 = ("s", ["a", "b", "c"], ["a-b", "b-c"], ["a", "b"], ["b", "c"])
    fp3 = msg.FramePacker(*args3, contact=True, com=False, compiled=compiled)
    for name in ("q", "p_prox", "p_dist", "valid", "flags", "angle", "axis", "joint_valid", "limit", "contact",
                 "contact_conf"):           # each field in turn a strided view (which the kernel does not take)
        f = _frame(rng, 3, 2, True, False)
        f[name] = np.repeat(f[name], 2, axis=0)[::2]
        assert not f[name].flags.c_contiguous
        assert fp3.pack(5, 6, 7, **f) == msg.pack(_ref(args3, 5, 6, 7, f)), name
    f = _frame(rng, 2, 1, True, False)            # and of other dtypes
    f["flags"] = f["flags"].astype(np.int32)
    f["angle"] = f["angle"].astype(np.float32).astype(np.float64).astype(">f8")
    assert fp.pack(5, 6, 7, **f) == msg.pack(_ref(args, 5, 6, 7, f))
