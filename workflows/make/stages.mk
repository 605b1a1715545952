# Stage rules. Inputs: WORK, IMAGES, MERG3R, and <STAGE>_ARGS for extra stage options.
# $(call merg3r_stage,NAME,UPSTREAM STAGES,OPTIONS) defines the stamp and manifest rules.

STAMPS := $(WORK)/.stamps

.PHONY: FORCE all
FORCE:

define merg3r_stage
$(STAMPS)/$(1).stamp: FORCE
	@mkdir -p $(STAMPS)
	@$(MERG3R) $(1) $(WORK) $(3) --write-stamp $$@

$(WORK)/$(1)/manifest.json: $(STAMPS)/$(1).stamp $(foreach u,$(2),$(WORK)/$(u)/manifest.json)
	$(MERG3R) $(1) $(WORK) $(3)

.PHONY: $(1)
$(1): $(WORK)/$(1)/manifest.json
endef

$(eval $(call merg3r_stage,embed,,--images $(IMAGES) $(EMBED_ARGS)))
$(eval $(call merg3r_stage,order,embed,$(ORDER_ARGS)))
$(eval $(call merg3r_stage,partition,order,$(PARTITION_ARGS)))
$(eval $(call merg3r_stage,infer-subset,embed partition,$(INFER_ARGS)))
$(eval $(call merg3r_stage,align,embed infer-subset,$(ALIGN_ARGS)))
$(eval $(call merg3r_stage,match,embed order partition infer-subset align,$(MATCH_ARGS)))
$(eval $(call merg3r_stage,track,embed infer-subset align match,$(TRACK_ARGS)))

all: $(WORK)/track/manifest.json
