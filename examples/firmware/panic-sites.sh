#!/usr/bin/env bash
# Counts the call sites of panic entry points (core::panicking::*, slice
# index failures, ...) in a firmware ELF, and lists core::fmt symbols.
# Usage: panic-sites.sh FIRMWARE.elf
set -euo pipefail
bin="$(rustc --print sysroot)/lib/rustlib/$(rustc -vV | sed -n 's/^host: //p')/bin"
elf="$1"
"$bin/llvm-objdump" -d --no-show-raw-insn -C "$elf" \
    | grep -E '^\s+[0-9a-f]+:\s+(bl|b|b\.w)\s' \
    | grep -E '<(core::panicking::|core::slice::index::|core::option::unwrap_failed|core::option::expect_failed|core::result::unwrap_failed|core::cell::panic_|rust_begin_unwind|core::str::slice_error_fail)' \
    | sed -E 's/.*<([^>+]*).*/\1/' | sort | uniq -c | sort -rn || true
echo "core::fmt symbols: $("$bin/llvm-nm" -C "$elf" | grep -c 'core::fmt' || true)"
