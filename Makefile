PY      ?= python3.11
VENV    := .venv
VPY     := $(VENV)/bin/python
STAMP   := $(VENV)/.stack-installed
OUT     ?= out

.PHONY: venv browser test demo bench bench-lava bench-variants bench-kernels bench-train bench-report bench-targets bench-stream bench-netx stream-results trigger-results resources-table report-artifact-results clean

venv: $(STAMP)

# The venv is rebuilt only when the pinned stack changes; a second run reuses it.
$(STAMP): requirements/stack.txt requirements/lava.txt pyproject.toml setup.py
	test -x $(VPY) || $(PY) -m venv $(VENV)
	$(VPY) -m pip install -q -r requirements/stack.txt
	$(VPY) -m pip install -q --no-deps --ignore-requires-python -r requirements/lava.txt
	$(VPY) -m pip install -q --no-deps --no-build-isolation -e .
	touch $(STAMP)

# two workers, whole files each: Lava's runs leave a core idle much of the time (a verify run
# uses 1.2 of 2 cores), so the suite takes about half as long as in one process
test: venv browser
	$(VPY) -m pytest -q -n 2 --dist loadfile

# Debian's Chromium: the report's HTML is checked in a real headless browser
browser:
	@command -v chromium >/dev/null || { export DEBIAN_FRONTEND=noninteractive; \
	  apt-get install -y -qq chromium >/dev/null 2>&1 || \
	  { apt-get update -qq && apt-get install -y -qq chromium >/dev/null; }; }

demo: venv
	$(VPY) -m eevact.demo --out $(OUT)/demo

bench: bench-lava bench-variants bench-kernels bench-train bench-report bench-stream bench-netx

# reference vs Lava throughput and memory (about 10 minutes)
bench-lava: venv
	$(VPY) benchmarks/bench.py --out benchmarks/results

# reference vs Lava and verify wall time for every variant of the model family (tiny, each
# trained 3 epochs first: about 20 minutes)
bench-variants: venv
	$(VPY) benchmarks/bench.py --variants --out benchmarks/results

# the event-driven synapse kernels against the dense operators over input density (a minute)
bench-kernels: venv
	$(VPY) benchmarks/bench.py --kernels --out benchmarks/results

# training throughput and per-variant cost of the float model family (a few minutes)
bench-train: venv
	$(VPY) benchmarks/train_bench.py --out benchmarks/results

# eevact report's default grid on a tiny model, and a fine-tuning step against a training
# step for every variant (about 6 minutes)
bench-report: venv
	$(VPY) benchmarks/quantization_bench.py --out benchmarks/results

# the accuracy-vs-quantization targets of the tiny family: fine-tunes at 6 and 4 bits and a
# full report per variant (about 50 minutes; resumes) -> docs/results/finetune-tiny
bench-targets: venv
	$(VPY) benchmarks/finetune_targets.py --out docs/results/finetune-tiny

# streaming at batch 1: steps/s and peak memory over a 1- and a 10-minute stream, per variant
# and for the paper preset (about 20 minutes)
bench-stream: venv
	$(VPY) benchmarks/stream_bench.py --out benchmarks/results

# the trigger on untrimmed synthetic streams: calibration, stream metrics, one stream on Lava
# too (about 15 minutes) -> docs/results/stream-tiny
stream-results: venv
	$(VPY) benchmarks/stream_results.py --out docs/results/stream-tiny

# the trigger trained for its task (train --streams), before and after, against issue 22's
# targets; one stream on Lava too (about 90 minutes on 2 cores) -> docs/results/trigger-tiny
trigger-results: venv
	$(VPY) benchmarks/trigger_results.py --out docs/results/trigger-tiny

# Loihi 2 resources (neurons, synapses, memory, neuro-cores, chips, measured SynOps/step) of
# every variant, tiny and paper size (about 10 minutes) -> docs/results/loihi2-resources
resources-table: venv
	$(VPY) benchmarks/resources_table.py --out docs/results/loihi2-resources

# eevact report on an exported tiny PLIF (its own integers narrowed, as for a netx import)
# beside the report on its float model (data/synth from 'eevact data synth'; about 5 minutes)
report-artifact-results: venv
	$(VPY) benchmarks/artifact_report.py --out docs/results/report-artifact-tiny

# published netx networks (lava-dl's PilotNet LIF and PilotNet SDNN): netx on Lava against the
# reference, and bit-exact over the Lava steps (about a minute)
bench-netx: venv
	$(VPY) benchmarks/netx_bench.py --out benchmarks/results

clean:
	rm -rf $(VENV) $(OUT)
