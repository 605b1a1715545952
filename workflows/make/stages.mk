# Stage rules. Inputs: WORK, IMAGES, MERG3R, DEVICES, and <STAGE>_ARGS for extra stage options.
#
# $(call merg3r_stage,NAME,UPSTREAM STAGES,OPTIONS) defines the stamp and manifest rules of a
# stage. The fanned-out stage infer-subset gets one target per subset: the list of subsets is a
# fragment generated from the partition artifact ($(WORK)/.make/infer-subset.units.mk), so
# `make -j4` runs four subsets at once, each on a device of DEVICES (round-robin). A subset's
# stamp holds the parameters and its images' content hashes: a changed image reruns exactly the
# subsets that hold it, and what follows.
#
# The stamps of all stages are written by one `merg3r make-stamps` process per Make invocation
# (and those of a fanned stage's units by one more, after its upstream stages), not one process
# per stamp: a Make run with nothing to do starts two processes instead of one per stage and
# subset. Each stamp has an empty recipe after the writer, so Make reads its modification time
# again and reruns a stage only when its stamp really changed. The stamp paths are those of
# `Workspace.stamp_path`: $(WORK)/.stamps/STAGE.stamp and $(WORK)/.stamps/STAGE/UNIT.stamp.

STAMPS := $(WORK)/.stamps
comma := ,
DEVICE_LIST := $(subst $(comma), ,$(DEVICES))

.PHONY: FORCE all
FORCE:

# every stage's stamp arguments, "::STAGE OPTIONS", for the one make-stamps process
MERG3R_STAMP_GROUPS :=

$(STAMPS)/.write-stamps: FORCE
	@$(MERG3R) make-stamps $(WORK) -- $(MERG3R_STAMP_GROUPS)

define merg3r_stage
MERG3R_STAMP_GROUPS += ::$(1) $(3)
$(STAMPS)/$(1).stamp: $(STAMPS)/.write-stamps ;

$(WORK)/$(1)/manifest.json: $(STAMPS)/$(1).stamp $(foreach u,$(2),$(WORK)/$(u)/manifest.json)
	$(MERG3R) $(1) $(WORK) $(3)

.PHONY: $(1)
$(1): $(WORK)/$(1)/manifest.json
endef

# --device for unit $(1): the ($(1) mod n)-th entry of DEVICES (nothing when DEVICES is empty)
merg3r_device = $(if $(DEVICE_LIST),--device $(word $(shell echo $$(( $(1) % $(words $(DEVICE_LIST)) + 1 ))),$(DEVICE_LIST)))

# $(call merg3r_unit,STAGE,UPSTREAM STAGES,OPTIONS,INDEX,NAME): one unit of a fanned-out stage
define merg3r_unit
$(STAMPS)/$(1)/$(5).stamp: $(STAMPS)/$(1)/.write-stamps ;

$(WORK)/$(1)/$(5)/manifest.json: $(STAMPS)/$(1)/$(5).stamp
	$(MERG3R) $(1) $(WORK) --subset $(4) $(3) $(call merg3r_device,$(4))
endef

# $(call merg3r_fanned,STAGE,UPSTREAM STAGES,OPTIONS): per-unit targets and the stage manifest
define merg3r_fanned
$(WORK)/.make/$(1).units.mk: $(foreach u,$(2),$(WORK)/$(u)/manifest.json)
	@$(MERG3R) make-units $(WORK) $(1) --out $$@

MERG3R_STAMP_GROUPS += ::$(1) $(3)
$(STAMPS)/$(1).stamp: $(STAMPS)/.write-stamps ;

$(STAMPS)/$(1)/.write-stamps: FORCE $(foreach u,$(2),$(WORK)/$(u)/manifest.json)
	@$(MERG3R) make-stamps $(WORK) --units -- ::$(1) $(3)

$(foreach u,$(merg3r_units_$(1)),$(eval $(call merg3r_unit,$(1),$(2),$(3),$(word 1,$(subst :, ,$(u))),$(word 2,$(subst :, ,$(u))))))

$(WORK)/$(1)/manifest.json: $(STAMPS)/$(1).stamp $(foreach u,$(2),$(WORK)/$(u)/manifest.json) $(foreach u,$(merg3r_units_$(1)),$(WORK)/$(1)/$(word 2,$(subst :, ,$(u)))/manifest.json)
	$(MERG3R) $(1) $(WORK) $(3)

.PHONY: $(1)
$(1): $(WORK)/$(1)/manifest.json
endef

# Goals that only look at the workspace never build the unit list (which needs partition).
ifeq ($(filter-out status help slurm,$(or $(MAKECMDGOALS),all)),)
MERG3R_UNITS :=
else
MERG3R_UNITS := yes
endif

$(eval $(call merg3r_stage,embed,,--images $(IMAGES) $(EMBED_ARGS)))
$(eval $(call merg3r_stage,order,embed,$(ORDER_ARGS)))
$(eval $(call merg3r_stage,partition,embed order,$(PARTITION_ARGS)))
ifneq ($(MERG3R_UNITS),)
include $(WORK)/.make/infer-subset.units.mk
endif
$(eval $(call merg3r_fanned,infer-subset,embed partition,$(INFER_ARGS)))
$(eval $(call merg3r_stage,align,embed infer-subset,$(ALIGN_ARGS)))
$(eval $(call merg3r_stage,match,embed order partition infer-subset align,$(MATCH_ARGS)))
$(eval $(call merg3r_stage,track,embed infer-subset align match,$(TRACK_ARGS)))
$(eval $(call merg3r_stage,bundle-adjust,embed align track,$(BA_ARGS)))
$(eval $(call merg3r_stage,export,embed order partition infer-subset align match track bundle-adjust,$(EXPORT_ARGS)))

all: $(WORK)/export/manifest.json
