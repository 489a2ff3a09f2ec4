"""Fixtures shared by the test files."""
import pytest
import torch


@pytest.fixture
def one_thread():
    """torch on one thread for the test (training tests share 2 cores), restored after."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def single_threaded():
    """torch and the reference's numba kernels on one thread for a module, restored after:
    on 2 busy cores numba's per-step parallel region costs far more than the work."""
    import numba
    threads, numba_threads = torch.get_num_threads(), numba.get_num_threads()
    torch.set_num_threads(1)
    numba.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
    numba.set_num_threads(numba_threads)


@pytest.fixture(scope="module")
def active_tiny_model(tmp_path_factory, single_threaded):
    """A small synthetic dataset under ``root/data`` and an untrained tiny model for it, its
    fusion weights scaled ×20 so that the fusion layer and the readout are active, saved as
    ``root/run/model.pt``; one per test module, which runs single-threaded.
    ``(root, data, model_path, model, encoding)``."""
    from eevact.eventdata.dataset import read_meta
    from eevact.eventdata.events import Encoding
    from eevact.train.network import TwoStreamNet, preset_config, save_checkpoint
    from eevact.eventdata.synth import generate

    root = tmp_path_factory.mktemp("tiny-model")
    data = generate(root / "data", seed=3, n_subjects=2, test_subjects=1, repeats=1,
                    duration_us=(400_000, 500_000))
    meta = read_meta(data)
    encoding = Encoding.from_dict(meta["encoding"])
    torch.manual_seed(0)
    config = preset_config("tiny").replace(n_classes=len(meta["class_names"]),
                                           input_size=encoding.frame_shape[1:])
    model = TwoStreamNet(config).eval()
    with torch.no_grad():
        model.fusion.linear.weight.mul_(20.0)
    model_path = save_checkpoint(root / "run" / "model.pt", model, config, meta["class_names"],
                                 encoding.to_dict(), {"seed": 0})
    return root, data, model_path, model, encoding
