"""Per-message cost of the Foxglove well-known schemas in the recorder child: JSON with
Foxglove's JSON Schemas (orjson, ``logformat.encode_*``: what the log uses) against the
Foxglove SDK's own messages (``foxglove.messages``, protobuf, encoded in Rust) and against
protobuf (upb) classes built from the SDK's descriptors (what mcap's protobuf support
would write), from the same values the child has: Python floats of a cycle record.

Per message: ``/ee/pose`` (PoseInFrame), ``/tf`` (FrameTransforms, every link of the LWA3
URDF), ``/loop/events`` (Log); today's project-schema JSON of the pose for reference, and
the child's forward kinematics per q (Pinocchio, the orientation and the link placements).
Best of ``--repeat`` repeats of ``--number`` calls each. Prints figures, asserts nothing.

    .venv/bin/python benchmarks/bench_foxglove_encode.py [--number 20000] [--repeat 5]
"""
from __future__ import annotations

import argparse
import sys
import timeit
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import logformat as lf  # noqa: E402
from logformat.recorder import Kinematics  # noqa: E402
from scenario import default_urdf  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--number", type=int, default=20000, help="calls per repeat")
    ap.add_argument("--repeat", type=int, default=5, help="repeats (the best is printed)")
    args = ap.parse_args()
    warnings.simplefilter("ignore", DeprecationWarning)
    import foxglove.messages as fm
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    rng = np.random.default_rng(1)
    kin = Kinematics(default_urdf("lwa3").read_text())
    q = rng.uniform(-1, 1, 7).tolist()
    kin.update(q)
    p = rng.standard_normal(3).tolist()
    quat = kin.ee_orientation()
    tfs = kin.transforms()
    t_ns, cycle, text = 1_797_407_958_150_094_874, 123456, "clean stop: stopped by SIGTERM"
    sec, nsec = divmod(t_ns, 1_000_000_000)
    old_pose = {"position": p, "position_desired": rng.standard_normal(3).tolist(), "velocity": rng.standard_normal(3).tolist()}
    old_topic = lf.Topic("/ee/pose", "lwa3_hil.EePose", (lf.Field("position", "vector", "", 3),
                                                        lf.Field("position_desired", "vector", "", 3),
                                                        lf.Field("velocity", "vector", "", 3)))

    def sdk_pose():
        return fm.PoseInFrame(timestamp=fm.Timestamp(sec=sec, nsec=nsec), frame_id="base", pose=fm.Pose(
            position=fm.Vector3(x=p[0], y=p[1], z=p[2]),
            orientation=fm.Quaternion(x=quat[0], y=quat[1], z=quat[2], w=quat[3]))).encode()

    def sdk_tf():
        ts = fm.Timestamp(sec=sec, nsec=nsec)
        return fm.FrameTransforms(transforms=[fm.FrameTransform(
            timestamp=ts, parent_frame_id=par, child_frame_id=ch, translation=fm.Vector3(x=tr[0], y=tr[1], z=tr[2]),
            rotation=fm.Quaternion(x=r[0], y=r[1], z=r[2], w=r[3])) for par, ch, tr, r in tfs]).encode()

    def sdk_log():
        return fm.Log(timestamp=fm.Timestamp(sec=sec, nsec=nsec), level=fm.LogLevel.Info, message=text,
                      name="controller", file="", line=0).encode()

    def pb_class(sdk_cls, name):
        fds = descriptor_pb2.FileDescriptorSet.FromString(sdk_cls.get_schema().data)
        pool = descriptor_pool.DescriptorPool()
        for f in fds.file:
            pool.Add(f)
        return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))

    PbPose, PbTf, PbLog = (pb_class(c, n) for c, n in ((fm.PoseInFrame, "foxglove.PoseInFrame"),
                                                       (fm.FrameTransforms, "foxglove.FrameTransforms"),
                                                       (fm.Log, "foxglove.Log")))

    def pb_pose():
        m = PbPose(frame_id="base")
        m.timestamp.seconds, m.timestamp.nanos = sec, nsec
        pp, o = m.pose.position, m.pose.orientation
        pp.x, pp.y, pp.z = p
        o.x, o.y, o.z, o.w = quat
        return m.SerializeToString()

    def pb_tf():
        m = PbTf()
        for par, ch, tr, r in tfs:
            t = m.transforms.add(parent_frame_id=par, child_frame_id=ch)
            t.timestamp.seconds, t.timestamp.nanos = sec, nsec
            t.translation.x, t.translation.y, t.translation.z = tr
            t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w = r
        return m.SerializeToString()

    def pb_log():
        m = PbLog(level=2, message=text, name="controller")
        m.timestamp.seconds, m.timestamp.nanos = sec, nsec
        return m.SerializeToString()

    assert PbPose.FromString(sdk_pose()).pose.position.x == p[0] and PbPose.FromString(pb_pose()).frame_id == "base"

    def us(f) -> tuple[float, int]:
        best = min(timeit.repeat(f, number=args.number, repeat=args.repeat)) / args.number * 1e6
        return best, len(f())

    rows = [
        ("/ee/pose PoseInFrame", lambda: lf.encode_pose(cycle, t_ns, p, quat), sdk_pose, pb_pose),
        (f"/tf FrameTransforms ({len(tfs)} links)", lambda: lf.encode_transforms(cycle, t_ns, tfs), sdk_tf, pb_tf),
        ("/loop/events Log", lambda: lf.encode_log(cycle, t_ns, "info", text), sdk_log, pb_log),
    ]
    print(f"per message, best of {args.repeat} x {args.number} calls [us] (bytes)")
    print(f"{'message':34s} {'JSON (orjson)':>16s} {'foxglove SDK':>16s} {'protobuf (upb)':>16s}")
    for name, *fs in rows:
        cells = [f"{t:7.2f} ({b:4d})" for t, b in map(us, fs)]
        print(f"{name:34s} " + " ".join(f"{c:>16s}" for c in cells))
    t_old, b_old = us(lambda: old_topic.encode(cycle, old_pose))
    print(f"{'(before) /ee/pose lwa3_hil.EePose':34s} {t_old:7.2f} ({b_old:4d})")
    t_fk, _ = us(lambda: kin.update(q) or kin.ee_orientation())
    t_tf, _ = us(lambda: kin.transforms())
    print(f"child FK per q (LWA3): update + orientation {t_fk:.2f} us; link placements for /tf {t_tf:.2f} us")


if __name__ == "__main__":
    main()
