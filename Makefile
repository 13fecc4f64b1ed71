# liverreg: dolfinx & co come from Debian (docker/packages.txt); the venv only adds
# the pip dependencies on top of them (--system-site-packages).
#   make venv | test | demo | test-other-release | clean
# VENV selects the venv dir (tools/other-release.sh uses .venv-<release>);
# PYTEST_ARGS is passed to pytest, e.g. make test PYTEST_ARGS='-x -k mpi'.

SHELL := /bin/bash
VENV ?= .venv
PYTHON := $(VENV)/bin/python
PACKAGES := docker/packages.txt

# OpenMPI refuses to run as root (CI, containers, chroots) unless told twice.
export OMPI_ALLOW_RUN_AS_ROOT := 1
export OMPI_ALLOW_RUN_AS_ROOT_CONFIRM := 1
# Let tests start more ranks than there are cores (OpenMPI 4, then 5).
export OMPI_MCA_rmaps_base_oversubscribe := 1
export PRTE_MCA_rmaps_default_mapping_policy := :oversubscribe
# Tests run on one machine: OpenMPI 5 warns about every interface it cannot pair.
export OMPI_MCA_btl_tcp_if_include := lo

.PHONY: venv system-packages test demo test-other-release clean

venv: $(VENV)/.installed

# Cheap when all is installed, so it runs every time (catches a removed package).
system-packages:
	@tools/install-packages.sh $(PACKAGES)

# numpy stays the Debian one: dolfinx, petsc4py, scipy and h5py are built against it.
# The '*' .gitignore keeps any venv dir out of git (.gitignore only knows .venv/).
$(VENV)/.installed: pyproject.toml $(PACKAGES) | system-packages
	/usr/bin/python3 -m venv --system-site-packages $(VENV)
	echo '*' > $(VENV)/.gitignore
	/usr/bin/python3 -c 'import numpy; print("numpy==" + numpy.__version__)' > $(VENV)/constraints.txt
	$(PYTHON) -m pip install -c $(VENV)/constraints.txt -e '.[test]'
	touch $@

test: venv
	$(PYTHON) -m pytest tests $(PYTEST_ARGS)

# The force-estimation and sparse-registration demos (liverreg demo --help for others).
demo: venv
	$(VENV)/bin/liverreg demo --out output

# The test suite under the other supported Debian release, in a chroot.
test-other-release:
	tools/other-release.sh

clean:
	rm -rf .venv .venv-* output
