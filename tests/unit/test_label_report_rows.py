"""A label report reads each registered object by the schema its run was written with: a run of
older workers, whose RegisteredObject lacks the later checks, reports them as None instead of
failing (the decoder builds its classes from the MCAP's own schema, not from schemas/)."""

from __future__ import annotations

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from factory.pipelines.label import LATER_FIELDS, object_row
from schemas import physim_pb2 as pbm


def older_registered_object_class() -> type:
    """RegisteredObject as an older schema declared it: without the LATER_FIELDS, nor `instance`."""
    fdp = descriptor_pb2.FileDescriptorProto()
    pbm.DESCRIPTOR.CopyToProto(fdp)
    (msg,) = [m for m in fdp.message_type if m.name == "RegisteredObject"]
    kept = [f for f in msg.field if f.name not in (*LATER_FIELDS, "instance")]
    assert len(kept) == len(msg.field) - len(LATER_FIELDS) - 1
    del msg.field[:]
    msg.field.extend(kept)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{fdp.package}.RegisteredObject"))


def registered() -> pbm.RegisteredObject:
    return pbm.RegisteredObject(class_name="kleenex_tissue_box", accepted=False, reason="beyond the bin's walls 0.23 > 0.05", lcp=0.61234,
                                rmse_m=0.004, segment_inside=0.8123, segment_inside_carved=0.97, wall_share=0.2345, instance=2)


def test_a_current_run_reports_every_check():
    row = object_row(registered(), 0)
    assert (row["segment_inside"], row["segment_inside_carved"], row["wall_share"]) == (0.812, 0.97, 0.234)
    assert row["lcp"] == 0.612 and row["rmse_mm"] == 4.0 and row["instance"] == 2 and row["reason"].startswith("beyond the bin's walls")


def test_an_older_run_reports_the_checks_it_did_not_record_as_none():
    old = older_registered_object_class().FromString(registered().SerializeToString())  # the later fields: unknown there
    row = object_row(old, 3)
    assert all(row[name] is None for name in LATER_FIELDS) and row["instance"] == 1  # one instance a class, before there were more
    assert row == {**object_row(registered(), 3), **{name: None for name in LATER_FIELDS}, "instance": 1}
