# merg3r-flow: `make scene=NAME` reruns only the stale stages of work/NAME from data/NAME.
#
#   make scene=barn                      # images in data/barn/images, workspace work/barn
#   make scene=barn ORDER_ARGS="--k 20"  # stage options; a change reruns that stage and after
#   make status scene=barn
#
# Each stage's target is its manifest. A per-stage stamp (work/NAME/.stamps/STAGE.stamp) holds
# the resolved parameters and input fingerprints; it is rewritten only when they change, so a
# second `make` with nothing changed runs no stage command at all.

scene ?= demo
DATA ?= data/$(scene)
WORK ?= work/$(scene)
IMAGES ?= $(DATA)/images
MERG3R ?= merg3r

.DEFAULT_GOAL := all

include workflows/make/stages.mk

.PHONY: status
status:
	$(MERG3R) status $(WORK)
