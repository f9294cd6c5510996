# dmpc front door. Every target bootstraps .venv itself; `make demo` and `make test` on a fresh machine.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export PYTHONDONTWRITEBYTECODE := 1

.PHONY: setup demo simulate test lint bench models models-paper models-paper-table models-quick schemas swarm images e2e soak secrets reproduce system-deps clean \
	pi-image pi-image-test grafana-password

setup: $(STAMP)

# torch (extra `train`) is pinned to the CPU build on disk; it is needed by the trainer tests only. Dask distributed
# (extra `cluster`) is what tests/test_cluster.py and `dmpc reproduce --cluster` run on.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev,plots,train,cluster]'
	touch $@

# A real Prometheus server for the integration test (Debian package; promtool checks deploy/).
system-deps:
	@command -v prometheus >/dev/null 2>&1 && command -v promtool >/dev/null 2>&1 || \
	  { echo "installing Debian package prometheus" >&2; apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq prometheus >/dev/null; }

demo: setup
	$(PY) -m tools.demo

simulate: setup
	$(VENV)/bin/dmpc simulate --agents 4 --duration-s 100 --out runs/simulate --plot

# pytest exit code 5 means no test ran: that is a failure of the run we meant.
test: setup system-deps
	@$(PY) -m pytest tests; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: pytest collected no tests" >&2; exit 1; fi; exit $$rc

lint: setup
	$(VENV)/bin/ruff check .

bench: setup
	$(PY) -m tools.bench.main

models: setup
	nice -n 5 $(VENV)/bin/dmpc train build --out models

# The paper's scale (2000 + 5 x 200 scenarios, every sequence, up to 200 epochs): one sitting of at most an hour per
# codec each time; run it again until every codec's training says early_stop or max_epochs, then copy the bundles.
models-paper: setup
	nice -n 5 $(VENV)/bin/dmpc train build --paper-scale --out build/models-paper

# The paper's codecs with the paper's Table settings at its scale (issue 26), SHRED first: one sitting of TRAIN_S
# seconds per codec (default 3000) that goes on after the last epoch of the one before. The work folder is in git
# (results/paper-table: the small checkpoints and the training records; the 268 MB recording is not, and is made
# again in about 5 minutes by the batched engine when missing), so a fresh clone of the same kind of machine resumes.
models-paper-table: setup
	nice -n 19 $(VENV)/bin/dmpc train build --paper-scale --paper-settings --codecs $(or $(CODECS),shred) \
	  --train-seconds $(or $(TRAIN_S),3000) --work results/paper-table --out build/models-paper-table

models-quick: setup
	$(VENV)/bin/dmpc train build --quick --out build/models-quick

schemas: setup
	$(PY) -m schemas.export

swarm: setup
	$(VENV)/bin/dmpc swarm --agents 4 --timing realtime --duration-s 60 --out runs/swarm

# The paper's scale takes about 7 to 8 hours on 2 cores (table-h20 alone about 4, measured: BENCHMARKS.md);
# `make reproduce SCENARIOS=20` caps every table cell (about 1.5 hours).
reproduce: setup
	$(VENV)/bin/dmpc reproduce all $(if $(SCENARIOS),--scenarios $(SCENARIOS))

# The runtime image for amd64 and arm64 and the offline Prometheus, built with or without a registry
# (Docker engine, debootstrap and qemu-user installed and started if missing; root). Prints the sizes.
images:
	deploy/images.sh $(if $(ARCH),--arch $(ARCH))

# The swarm's credentials for compose.yaml (dmpc secure init, run in the runtime image so that the files belong to
# the containers' user 10001 and to your group): ./secrets. SWARM defaults to .env's DMPC_SWARM, AGENTS to 4.
SWARM ?= $(or $(shell sed -n 's/^DMPC_SWARM=//p' .env 2>/dev/null),lab)
secrets:
	@test ! -e secrets || { echo "secrets/ exists: remove it to make new credentials (rotation)" >&2; exit 1; }
	mkdir -p secrets
	docker run --rm --user 0 -v "$(CURDIR)/secrets:/out" $${DMPC_IMAGE:-dmpc-agent:local} dmpc secure init \
	  --swarm $(SWARM) --agents $(or $(AGENTS),4) --out /out --router tls/router:7447 --router tls/localhost:7447 \
	  $(foreach r,$(ROUTER),--router $(r)) --owner 10001:$$(id -g)

# The deployment run for real (about 15 min the first time, 5 with cached images): images, `docker compose
# up` of 4 agents with SHRED, checks from outside, the alert of a stopped agent, an emulated arm64 agent.
# Last stdout line: one JSON object. Not part of `make test` (needs root and a Docker engine).
e2e: setup
	$(PY) -m tools.e2e

# The secured 4-agent SHRED swarm run after run for SOAK_S seconds through faults injected from outside (router and
# agent SIGKILL, an agent's link down, garbage from a valid identity), watched from /proc and a real Prometheus.
# Root (one agent in a network namespace). Results in build/soak/<stamp>/; last stdout line: one JSON object.
SOAK_S ?= 1800
soak: setup system-deps
	$(PY) -m tools.soak --seconds $(SOAK_S)

# Grafana reads GRAFANA_ADMIN_PASSWORD only when its volume is new. After changing it in .env: recreate the container
# with the new value, then write it into Grafana's database (through stdin: it never appears in a process list).
grafana-password:
	docker compose up -d grafana
	docker compose exec -T grafana sh -c 'printf %s "$$GF_SECURITY_ADMIN_PASSWORD" | grafana cli --homepath /usr/share/grafana admin reset-admin-password --password-from-stdin'

clean:
	rm -rf build runs .pytest_cache

# A flashable Raspberry Pi 4 image: Debian bookworm arm64 from Debian packages, the agent as a systemd service
# configured from dmpc-agent.env on the boot partition (deploy/pi/README.md). Root; stages cached in
# build/pi-image/cache. -> build/dmpc-pi-<version>-arm64.img, .img.xz, .img.bmap; JSON last line.
PI_IMAGE := build/dmpc-pi-$(shell sed -n 's/^version = "\(.*\)"/\1/p' pyproject.toml)-arm64.img
pi-image:
	nice -n 5 deploy/pi/image/build.sh

# That image booted in QEMU (-M virt, TCG, 2 cores) as agent 1 of an N = 2 sync swarm on this host, then checked
# over ssh (journal, a bad env file refused). Builds the image first if it is missing. JSON last line.
pi-image-test: setup
	@command -v qemu-system-aarch64 >/dev/null && command -v mcopy >/dev/null && command -v sfdisk >/dev/null || \
	  { echo "installing qemu-system-arm, mtools, fdisk" >&2; apt-get update -qq && DEBIAN_FRONTEND=noninteractive \
	    apt-get install -y -qq --no-install-recommends qemu-system-arm mtools fdisk openssh-client >/dev/null; }
	test -f $(PI_IMAGE) || $(MAKE) pi-image
	$(PY) -m tools.pi_image_test --image $(PI_IMAGE)
