#!/usr/bin/env bash
# A device call for a small remaining budget (< ~6 min): issue 3's missing row first (MJX jax impl physics at 4096
# worlds, usb then gear), then favla.bench.model at batch 1 for issue 6 (call_step.sh's sim_model step).
# usage: FAVLA_COMMIT=<hash> bash <this>, carry .wheels/sim (experiments/gpu/fetch_sim_wheels.sh).
exec bash "$(dirname "$0")/call_step.sh" sim_model
