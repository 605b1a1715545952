# merg3r-flow: `make scene=NAME` reruns only the stale stages of work/NAME from data/NAME.
#
#   make scene=barn                      # images in data/barn/images, workspace work/barn
#   make scene=barn ORDER_ARGS="--k 20"  # stage options; a change reruns that stage and after
#   make -j4 scene=barn DEVICES=cuda:0,cuda:1   # subsets in parallel, devices round-robin
#   make status scene=barn
#   make slurm scene=barn SLURM_ARGS="--gpus 1 --partition gpu"   # submit to a SLURM cluster
#
# Stage options: EMBED_ARGS ORDER_ARGS PARTITION_ARGS INFER_ARGS ALIGN_ARGS MATCH_ARGS TRACK_ARGS
# BA_ARGS EXPORT_ARGS.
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

.PHONY: status slurm
status:
	$(MERG3R) status $(WORK)

slurm:
	$(MERG3R) slurm submit $(WORK) --images $(IMAGES) $(SLURM_ARGS)
