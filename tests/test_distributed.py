"""``torchrun --nproc_per_node=2 -m eevact.train`` on CPU (gloo): the job finishes, rank 0
writes one model and one log, each rank trained on its own half of the data, and the
weights equal a one-process computation of the same steps with the two halves' gradients
averaged (what DistributedDataParallel must do), bit for bit. A rank that fails ends the
job instead of leaving the other waiting."""
import json
import os
import shutil
import signal
import socket
import subprocess
import sys

import pytest
import torch

from eevact.eventdata.dataset import EventDataset, collate_padded
from eevact.eventdata.events import Encoding
from eevact.train.losses import cem_loss
from eevact.train.network import NetworkConfig, TwoStreamNet, load_checkpoint
from eevact.eventdata.synth import generate
from eevact.train.training import (GRAD_CLIP_NORM, TRAIN_PRESETS, EpochSampler, calibrate_fusion,
                                   calibration_batch)

#: dropout 0: the one random draw of training that differs between the ranks
NETWORK = {"common": 2, "ventral": [4, 4, 6, 6], "dorsal": [2, 3, 3, 2], "fusion": 16, "dropout": 0.0}
SEED, BATCH, CROP_MS, WORLD = 2, 3, 50, 2


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def torchrun(data, out, config, timeout_s: int = 60, workers: int = 0,
             bound_s: float = 600) -> subprocess.CompletedProcess:
    """The job, in a session of its own; ``timeout_s``: its collectives' timeout
    (``EEVACT_DIST_TIMEOUT_S``); ``bound_s``: a safety bound only, after which the whole
    session is killed and the test fails."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", str(WORLD),
           "--master_addr", "127.0.0.1", "--master_port", str(free_port()),
           "-m", "eevact.train", "--data", str(data), "--out", str(out), "--config", str(config),
           "--epochs", "1", "--batch-size", str(BATCH), "--crop-ms", str(CROP_MS), "--seed", str(SEED),
           "--device", "cpu", "--threads", "1", "--workers", str(workers), "--quiet"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "EEVACT_DIST_TIMEOUT_S": str(timeout_s)}
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                          start_new_session=True) as proc:
        try:
            stdout, stderr = proc.communicate(timeout=bound_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)  # torchrun and every rank it started
            stdout, stderr = proc.communicate()
            pytest.fail(f"torchrun still running after {bound_s} s:\n{stdout}{stderr}")
    return subprocess.CompletedProcess(cmd, proc.returncode, stdout, stderr)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("ddp")
    # 12 classes x 2 subjects; s01 is the test split: 12 training recordings, 32x32 frames
    data = generate(root / "data", seed=5, n_subjects=2, test_subjects=1, repeats=1,
                    duration_us=(120_000, 160_000), frame_size=32)
    config = root / "net.toml"
    config.write_text("[network]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in NETWORK.items()))
    return root, data, config


@pytest.fixture(scope="module")
def run(setup):
    root, data, config = setup
    out = root / "run"
    # one DataLoader worker per process: results must not depend on it (checked below)
    return data, out, torchrun(data, out, config, workers=1)


def test_torchrun_two_processes_finish_and_rank0_writes_once(run):
    _, out, done = run
    assert done.returncode == 0, done.stdout + done.stderr
    # `eevact train` prints the model path once per process (the two prints may interleave)
    assert done.stdout.count(str(out / "model.pt")) == WORLD
    assert sorted(p.name for p in out.iterdir()) == ["model.pt", "train_log.json", "train_state.pt"]
    model, checkpoint = load_checkpoint(out / "model.pt")
    assert checkpoint["metadata"]["world_size"] == WORLD
    assert checkpoint["metadata"]["global_batch_size"] == WORLD * BATCH
    log = json.loads((out / "train_log.json").read_text())
    assert len(log) == 1
    # each rank saw its own half of the 12 recordings
    assert log[0]["samples"] == 12 and log[0]["samples_per_rank"] == [6, 6]


def test_weights_equal_one_process_run_with_averaged_gradients(run):
    data, out, done = run
    assert done.returncode == 0, done.stderr
    _, checkpoint = load_checkpoint(out / "model.pt")
    config = NetworkConfig.from_dict(checkpoint["config"])
    threads = torch.get_num_threads()
    with torch.random.fork_rng(devices=[]):
        torch.set_num_threads(1)
        try:
            torch.manual_seed(SEED)
            net = TwoStreamNet(config)
            dataset = EventDataset(data, "train", Encoding.from_dict(checkpoint["encoding"]),
                                   crop_us=CROP_MS * 1000, augment=True, seed=SEED)
            frames, _, lengths = calibration_batch(dataset, BATCH)
            calibrate_fusion(net, frames, lengths)
            optimizer = torch.optim.Adam(net.parameters(), lr=TRAIN_PRESETS["tiny"]["lr"])
            shares = [[i for _, i in EpochSampler(dataset, num_replicas=WORLD, rank=r, shuffle=True, seed=SEED)]
                      for r in range(WORLD)]
            assert sorted(shares[0] + shares[1]) == list(range(12))      # disjoint halves
            steps = -(-len(shares[0]) // BATCH)
            scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=steps)
            dataset.set_epoch(0)
            for k in range(steps):
                grads = []
                for share in shares:
                    f, y, n = collate_padded([dataset[i] for i in share[k * BATCH:(k + 1) * BATCH]])
                    net.zero_grad(set_to_none=True)
                    cem_loss(net(f.float()), y, n).backward()
                    grads.append([p.grad.clone() for p in net.parameters()])
                for p, *g in zip(net.parameters(), *grads):
                    p.grad = sum(gi / WORLD for gi in g)
                torch.nn.utils.clip_grad_norm_(net.parameters(), GRAD_CLIP_NORM)
                optimizer.step()
                scheduler.step()
        finally:
            torch.set_num_threads(threads)
    trained = checkpoint["state_dict"]
    for name, p in net.named_parameters():
        assert torch.equal(trained[name], p.detach()), name


def test_a_failing_rank_does_not_hang_the_other(setup, tmp_path):
    _, data, config = setup
    # a recording only rank 1 reads (its share, not in the calibration batch) is damaged
    broken = shutil.copytree(data, tmp_path / "data")
    dataset = EventDataset(broken, "train", None)
    calibration = set(torch.linspace(0, len(dataset) - 1, BATCH).long().tolist())
    rank1 = [i for _, i in EpochSampler(dataset, num_replicas=WORLD, rank=1, shuffle=True, seed=SEED)]
    victim = next(i for i in rank1 if i not in calibration)
    path = dataset.records[victim].path
    path.write_bytes(b"not a recording")
    # the collectives' timeout far beyond torchrun()'s bound: a rank left waiting in one
    # would hold the job past that bound and fail the test there, so a job that ends has
    # ended because the failing rank's error ended it
    done = torchrun(broken, tmp_path / "run", config, timeout_s=24 * 3600)
    assert done.returncode != 0
    assert f"{path}: cannot load events" in done.stderr, done.stderr   # rank 1's own error
    assert "timed out" not in done.stderr.lower(), done.stderr
    assert not (tmp_path / "run" / "model.pt").exists()
