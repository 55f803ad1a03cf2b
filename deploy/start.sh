#!/bin/sh
# The image's command: the prestart step, then `exotune serve` in this process's place (so
# it receives the container's stop signal). Arguments go to `exotune serve`.
set -eu
sh "$(dirname "$0")/prestart.sh"
exec exotune serve "$@"
