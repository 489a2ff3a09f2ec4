"""The HDF5 export artifact: exact round trip, damaged and foreign files, atomic writes."""
import dataclasses
import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from eevact.deploy.artifact import read_artifact, read_report, write_artifact
from eevact.errors import InputError
from eevact.quantize.convert import quantize_model
from eevact.quantize.ir import (ADLIF, EGRU, EGU, NODE_TYPES, Dense, Flatten, Input, IntNetwork,
                                LIReadout)
from eevact.train.network import PRESETS, TwoStreamNet

ENCODING = {"sensor_size": [24, 16], "crop_size": [16, 16], "downsample": 2, "bin_us": 2000,
            "max_count": 9}
ROOT = Path(__file__).resolve().parents[1]
CLASSES = ["wave", "clap", "jump", "run", "sit", "stand", "kick", "punch", "bow", "spin"]


@pytest.fixture(scope="module")
def quantized():
    torch.manual_seed(11)
    model = TwoStreamNet(PRESETS["tiny"].replace(input_size=[8, 8], common_stride=1)).eval()
    net, report = quantize_model(model, class_names=CLASSES, encoding=ENCODING, dt_us=2000,
                                 provenance={"source_sha256": "ab" * 32, "tool_version": "0.1.0",
                                             "created_by": "test", "nested": {"list": [1, 2.5, "x"]}},
                                 early_threshold=0.5, mean_threshold=0.2)
    return net, report.to_dict()


@pytest.fixture
def artifact(tmp_path, quantized):
    net, report = quantized
    return write_artifact(tmp_path / "net.h5", net, report=report)


def test_round_trip_is_exact_field_by_field(artifact, quantized):
    net, report = quantized
    back = read_artifact(artifact)
    assert list(back.nodes) == list(net.nodes)
    assert {type(n).__name__ for n in back.nodes.values()} == set(NODE_TYPES) - GATED_TYPES - SDN_TYPES
    _assert_same_nodes(net, back)
    assert back.dt_us == 2000 and back.class_names == CLASSES and back.encoding == {**ENCODING}
    assert read_report(artifact) == report


#: Node types the PLIF fixture lacks; ``gated_network`` covers them.
GATED_TYPES = {"ADLIF", "EGU", "EGRU"}
#: netx's sigma-delta neurons: ``tests/test_netx_sdnn.py`` round-trips a network of them.
SDN_TYPES = {"Delta", "SigmaDelta", "Sigma"}


def gated_network() -> IntNetwork:
    """A hand-made network with every node type the PLIF fixture lacks: adLIF, EGU and a
    recurrent EGRU (its own payloads back through a Dense on a recurrent edge)."""
    rng = np.random.default_rng(0)

    def w(o, i):
        return rng.integers(-128, 128, (o, i))

    table = np.linspace(0, 4096, 9).astype(np.int64)
    nodes = {
        "input": Input((2, 2, 2), max_count=3), "flat": Flatten((2, 2, 2)),
        "d1": Dense(w(4, 8), num_message_bits=2),
        "adlif": ADLIF((4,), dv=np.array([100, 200, 300, 400]), dw=np.array(50), ka=np.array([-7, 0, 9, 1000]),
                       kb=np.array([5, 6, 7, 8]), bias=np.array([0, -1, 2, 3]), vth=77, same_step=1,
                       v_init=np.array([-9, 0, 9, 99]), w_init=np.array(-4)),
        "d2": Dense(w(6, 4)),
        "egu": EGU(3, gate_lo=-512, gate_shift=7, gate_table=table, bias_u=np.array([1, 2, 3]),
                   bias_z=np.array([-1, 0, 1]), vth=np.array([10, 20, 30]), event_shift=2,
                   c_init=np.array([-300, 0, 5])),
        "d3": Dense(w(6, 3), weight_exp=-3, num_message_bits=16),
        "egru": EGRU(2, gate_lo=-512, gate_shift=7, gate_table=table, tanh_lo=-256, tanh_shift=6,
                     tanh_table=np.linspace(-4096, 4096, 9).astype(np.int64), bias_u=np.array([1, 2]),
                     bias_r=np.array([3, 4]), bias_z=np.array([5, 6]), bias_hz=np.array([7, 8]),
                     vth=np.array([900, 1000]), event_shift=1, c_init=np.array([-70, 8])),
        "rec": Dense(w(6, 2), weight_exp=-4, num_message_bits=16),
        "d4": Dense(w(2, 2), num_message_bits=16),
        "readout": LIReadout(2, np.array([10, 20]), np.array([0, 0]), 5, 6, early_on=0, mean_on=1),
    }
    chain = ["input", "flat", "d1", "adlif", "d2", "egu", "d3", "egru", "d4", "readout"]
    edges = list(zip(chain, chain[1:])) + [("egru", "rec")]
    return IntNetwork(nodes=nodes, edges=edges, dt_us=1000, class_names=["a", "b"],
                      recurrent_edges=[("rec", "egru")])


def test_gated_node_types_and_a_recurrent_edge_round_trip(tmp_path):
    net = gated_network()
    net.validate()
    back = read_artifact(write_artifact(tmp_path / "gated.h5", net, report=None))
    assert {type(n).__name__ for n in back.nodes.values()} >= GATED_TYPES
    assert back.edges == net.edges and back.recurrent_edges == [("rec", "egru")]
    _assert_same_nodes(net, back)
    assert net.latency()["egru"] == 3 and net.latency()["rec"] == 4


def test_initial_states_missing_from_a_version_2_file_read_as_zero(tmp_path):
    """A version 2 file written before an initial state existed (no ``c_init``, ``v_init``,
    ``w_init``) meant that state to start at 0; any other missing field is still an error."""
    path = write_artifact(tmp_path / "gated.h5", gated_network(), report=None)
    with h5py.File(path, "a") as f:
        for key in ("egu/c_init", "egru/c_init", "adlif/v_init", "adlif/w_init"):
            del f["nodes/" + key]
    back = read_artifact(path)
    for name, key in (("egu", "c_init"), ("egru", "c_init"), ("adlif", "v_init"), ("adlif", "w_init")):
        assert np.asarray(getattr(back.nodes[name], key)).tolist() == 0, (name, key)
    with h5py.File(path, "a") as f:
        del f["nodes/egu/bias_z"]
    with pytest.raises(InputError, match="'egu' lacks dataset 'bias_z'"):
        read_artifact(path)


def test_lif_periodic_reset_round_trips_and_is_optional(tmp_path, quantized):
    """A LIF's ``reset_interval``/``reset_offset`` (added within version 2) are attributes
    that round-trip; a file without them (every one written before, e.g. the committed
    ``docs/results`` artifacts) reads as no reset; an offset not below its interval is
    refused naming the node."""
    net = dataclasses.replace(quantized[0], nodes=dict(quantized[0].nodes))
    net.nodes["common.lif"] = dataclasses.replace(net.nodes["common.lif"], reset_interval=17,
                                                  reset_offset=16)
    path = write_artifact(tmp_path / "reset.h5", net, report=None)
    back = read_artifact(path)
    _assert_same_nodes(net, back)
    assert (back.nodes["common.lif"].reset_interval, back.nodes["common.lif"].reset_offset) == (17, 16)
    assert back.nodes["fusion.lif"].reset_interval == 0
    with h5py.File(path, "a") as f:
        assert int(f.attrs["format_version"]) == 2
        assert int(f["nodes/common.lif"].attrs["reset_interval"]) == 17
        for name in f["nodes"]:
            for key in ("reset_interval", "reset_offset"):
                f["nodes"][name].attrs.pop(key, None)
    assert all(getattr(n, "reset_interval", 0) == 0 for n in read_artifact(path).nodes.values())
    for old in ("docs/results/report-artifact-tiny/artifact.h5", "docs/results/stream-tiny/trigger.h5"):
        lifs = [n for n in read_artifact(ROOT / old).nodes.values() if hasattr(n, "reset_interval")]
        assert lifs and all((n.reset_interval, n.reset_offset) == (0, 0) for n in lifs)
    with h5py.File(path, "a") as f:
        f["nodes/common.lif"].attrs["reset_interval"] = np.int64(4)
        f["nodes/common.lif"].attrs["reset_offset"] = np.int64(4)
    with pytest.raises(InputError, match="'common.lif': reset_offset 4 must be below reset_interval 4"):
        read_artifact(path)


@pytest.mark.parametrize("change, message", [
    (lambda n: n.recurrent_edges.append(("d4", "readout")), "takes no recurrent input"),
    (lambda n: setattr(n.nodes["egu"], "c_init", np.array([1, 2])), "c_init has shape"),
    (lambda n: setattr(n.nodes["adlif"], "w_init", np.array([2 ** 23, 0, 0, 0])), "w_init outside"),
    (lambda n: n.recurrent_edges.__setitem__(0, ("adlif", "egru")), "must start at a synapse"),
    (lambda n: n.recurrent_edges.__setitem__(0, ("d2", "egru")), "closes no cycle"),
    (lambda n: n.edges.append(("rec", "egru")), "cycle in its forward edges"),
    (lambda n: n.edges.append(("d2", "egru")), "has 2 inputs"),
    (lambda n: setattr(n.nodes["egu"], "bias_u", np.array([1, 2])), "bias_u has shape"),
    (lambda n: setattr(n.nodes["adlif"], "ka", np.array([2048, 0, 0, 0])), "ka outside"),
    (lambda n: setattr(n.nodes["egru"], "gate_table", np.array([0, 4097])), "gate_table outside"),
])
def test_gated_network_validation_names_the_problem(change, message):
    net = gated_network()
    change(net)
    with pytest.raises(ValueError, match=message):
        net.validate()


def _assert_same_nodes(net, back):
    for name, node in net.nodes.items():
        other = back.nodes[name]
        assert type(other) is type(node)
        for f in dataclasses.fields(node):
            a, b = getattr(node, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray):
                assert b.dtype == np.int64 and b.shape == a.shape, (name, f.name)
                np.testing.assert_array_equal(b, a)
            else:
                assert type(b) is type(a) and b == a, (name, f.name, a, b)
    assert back.edges == net.edges and all(isinstance(e, tuple) for e in back.edges)
    assert back.recurrent_edges == net.recurrent_edges
    assert back.dt_us == net.dt_us and back.class_names == net.class_names
    assert back.encoding == net.encoding and back.scales == net.scales
    assert back.metadata == net.metadata


def test_file_layout_matches_the_format_document(artifact, quantized):
    net, _ = quantized
    with h5py.File(artifact, "r") as f:
        assert f.attrs["format"] == "eevact-ir" and int(f.attrs["format_version"]) == 2
        assert int(f.attrs["dt_us"]) == 2000 and f.attrs["source_sha256"] == "ab" * 32
        assert f.attrs["created_by"] == "test" and f.attrs["tool_version"] == "0.1.0"
        conv = f["nodes/common.conv"]
        assert conv.attrs["type"] == "Conv" and int(conv.attrs["order"]) == 1
        assert conv["weight"].dtype == np.int64 and conv["weight"].shape == (8, 2, 3, 3)
        assert list(conv.attrs["stride"]) == [1, 1] and list(conv.attrs["out_shape"]) == [8, 8, 8]
        assert int(f["nodes/common.lif"].attrs["du"]) == 4095
        edges = f["edges"].asstr()[()]
        assert edges.shape == (len(net.edges), 2) and tuple(edges[0]) == ("input", "common.conv")
        assert f["recurrent_edges"].shape in ((0,), (0, 2))  # a feed-forward network has none
        assert int(f["nodes/readout.li"].attrs["early_on"]) == 1  # an early threshold was given
        assert list(f["meta/class_names"].asstr()[()]) == CLASSES
        assert json.loads(f["meta/scales"].asstr()[()]) == net.scales


def test_version_1_files_still_load_with_their_old_meaning(artifact, quantized):
    """A version 1 file (before recurrent edges and the readout's trigger switches) reads as
    a network without recurrent edges whose triggers are on, as version 1 defined them."""
    net, _ = quantized
    with h5py.File(artifact, "a") as f:
        f.attrs["format_version"] = np.int64(1)
        del f["recurrent_edges"]
        for key in ("early_on", "mean_on"):
            del f["nodes/readout.li"].attrs[key]
    back = read_artifact(artifact)
    assert back.recurrent_edges == [] and back.edges == net.edges
    assert back.nodes["readout.li"].early_on == 1 and back.nodes["readout.li"].mean_on == 1
    with h5py.File(artifact, "a") as f:  # a version 2 file must have them
        f.attrs["format_version"] = np.int64(2)
        for key in ("early_on", "mean_on"):
            f["nodes/readout.li"].attrs[key] = np.int64(1)
    with pytest.raises(InputError, match="recurrent_edges"):
        read_artifact(artifact)


def _mutate(path, fn):
    with h5py.File(path, "a") as f:
        fn(f)


@pytest.mark.parametrize("mutation, message", [
    (lambda f: f.attrs.__setitem__("format", "netx"), "format 'netx'"),
    (lambda f: f.attrs.__setitem__("format_version", np.int64(7)), "format_version"),
    (lambda f: f.__delitem__("nodes/common.conv/weight"), "'common.conv' lacks dataset 'weight'"),
    (lambda f: f["nodes/fusion.lif"].attrs.__delitem__("vth"), "'fusion.lif' lacks attribute 'vth'"),
    (lambda f: f["nodes/ventral.flatten"].attrs.__setitem__("type", "MaxPool"), "unknown type 'MaxPool'"),
    (lambda f: f.__delitem__("edges"), "edges"),
    (lambda f: f.__delitem__("meta/class_names"), "class_names"),
    (lambda f: f["nodes/common.lif"].attrs.__setitem__("vth", np.int64(1 << 20)), "vth outside"),
])
def test_damaged_or_foreign_content_is_input_error(artifact, mutation, message):
    _mutate(artifact, mutation)
    with pytest.raises(InputError, match=message) as info:
        read_artifact(artifact)
    assert str(artifact) in str(info.value) and "\n" not in str(info.value)


def test_not_hdf5_truncated_and_missing_files(tmp_path, artifact):
    text = tmp_path / "notes.h5"
    text.write_text("not an hdf5 file\n")
    with pytest.raises(InputError, match="not a readable HDF5 file"):
        read_artifact(text)
    data = artifact.read_bytes()
    truncated = tmp_path / "truncated.h5"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="truncated.h5"):
        read_artifact(truncated)
    with pytest.raises(InputError, match="does not exist"):
        read_artifact(tmp_path / "absent.h5")


def test_interrupted_write_leaves_no_file_and_keeps_the_old_one(tmp_path, quantized):
    net, report = quantized
    target = tmp_path / "out.h5"
    broken = dataclasses.replace(net, metadata={**net.metadata, "oops": object()})  # not JSON
    with pytest.raises(TypeError):
        write_artifact(target, broken, report=None)
    assert list(tmp_path.iterdir()) == []
    write_artifact(target, net, report=report)
    before = target.read_bytes()
    with pytest.raises(TypeError):
        write_artifact(target, broken, report=None)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.h5"] and target.read_bytes() == before
    assert read_artifact(target).class_names == CLASSES


def test_report_is_optional(tmp_path, quantized):
    net, _ = quantized
    path = write_artifact(tmp_path / "bare.h5", net, report=None)
    assert read_report(path) is None
    assert list(read_artifact(path).nodes) == list(net.nodes)

