#!/bin/sh
# `reflectrig process` sharded over a Slurm job array by hand: what `process --slurm N`
# submits for you. Each task processes its part of the image into FIELD.parts/; merge the
# parts when every task has finished. From the folder the paths are relative to:
#
#   sbatch --array=1-8 --export=ALL,DATASET=capture,FIELD=capture.field contrib/slurm/process.sbatch
#   sbatch --dependency=afterok:JOBID --wrap 'reflectrig field merge capture.field.parts/part-*.field --out capture.field'
#
# Optional: METHOD (mba), BASIS (cdf97), RULE ("--threshold 0.002" or "--coeffs 256"),
# PRECISION (f16), REFLECTRIG (the program, if not on the PATH). The merged field is
# byte-identical to an unsharded `reflectrig process` of the same dataset and options.
#SBATCH --job-name=reflectrig-process
#SBATCH --output=slurm-%A_%a.out
set -eu
: "${DATASET:?set DATASET, the dataset folder}"
: "${FIELD:?set FIELD, the field file to make}"
mkdir -p "$FIELD.parts"
# RULE is two words on purpose.
# shellcheck disable=SC2086
exec "${REFLECTRIG:-reflectrig}" process "$DATASET" --method "${METHOD:-mba}" --basis "${BASIS:-cdf97}" ${RULE:---threshold 0.002} \
  --precision "${PRECISION:-f16}" --shard slurm --out "$FIELD.parts/part-$SLURM_ARRAY_TASK_ID.field"
