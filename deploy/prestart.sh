#!/bin/sh
# Before every start of the image: wait for the database (bounded: EXOTUNE_DB_WAIT_TIMEOUT
# seconds, 60 by default), then migrate it to the latest revision.
set -eu
exotune db wait --timeout "${EXOTUNE_DB_WAIT_TIMEOUT:-60}"
exotune db upgrade
