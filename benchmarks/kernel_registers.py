"""Registers and stack frame per thread of every kernel, compiled for a GPU architecture with
NVRTC, which needs no GPU: occupancy can be read on a machine without one. The rasteriser's
first two passes also with register caps of 64 and 80 (4 and 3 blocks of 256 per SM) (``rasterize_grid(max_registers=...)``),
whose spills show as stack.

    python benchmarks/kernel_registers.py            # sm_90 (H100/H200)
    python benchmarks/kernel_registers.py --arch 80

The numbers come from the cubin's ``.nv.info`` section (EIATTR_REGCOUNT 0x2f, EIATTR_FRAME_SIZE
0x11). Occupancy assumes blocks of 256 threads (Warp's default) and 64 Ki registers per SM
allocated in units of 8 per thread.
"""

from __future__ import annotations

import argparse
import struct
import tempfile
from pathlib import Path

import warp as wp

_REGCOUNT, _FRAME_SIZE = 0x2F, 0x11


def kernel_resources(cubin: bytes) -> dict[str, dict[str, int]]:
    """{kernel symbol: {"regs": n, "frame": bytes}} from a cubin (ELF64)."""
    shoff, = struct.unpack_from("<Q", cubin, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", cubin, 0x3A)
    sections = [struct.unpack_from("<IIQQQQIIQQ", cubin, shoff + i * shentsize) for i in range(shnum)]

    def cstr(offset: int) -> str:
        return cubin[offset:cubin.index(b"\0", offset)].decode()

    by_name = {cstr(sections[shstrndx][4] + s[0]): s for s in sections}
    symtab, strtab = by_name[".symtab"], by_name[".strtab"]
    symbols = [cstr(strtab[4] + struct.unpack_from("<I", cubin, symtab[4] + 24 * i)[0]) for i in range(symtab[5] // 24)]
    info = by_name[".nv.info"]
    out: dict[str, dict[str, int]] = {}
    p, end = info[4], info[4] + info[5]
    while p < end:
        fmt, attr = cubin[p], cubin[p + 1]
        if fmt == 0x04:  # EIFMT_SVAL: uint16 size, then the value (here: symbol index, value)
            size, = struct.unpack_from("<H", cubin, p + 2)
            if size == 8 and attr in (_REGCOUNT, _FRAME_SIZE):
                index, value = struct.unpack_from("<II", cubin, p + 4)
                out.setdefault(symbols[index], {})["regs" if attr == _REGCOUNT else "frame"] = value
            p += 4 + size
        elif fmt == 0x03:  # EIFMT_HVAL: a uint16 value
            p += 4
        elif fmt == 0x02:  # EIFMT_BVAL
            p += 3
        else:  # EIFMT_NVAL
            p += 2
    return {k: v for k, v in out.items() if "regs" in v}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arch", type=int, default=90)
    args = parser.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    from anymatch_warp.kernels import events, geometry, normals, raster

    print(f"sm_{args.arch}, warp {wp.__version__}; occupancy for blocks of 256 threads")
    print(f"{'kernel':<40} {'regs':>5} {'stack B':>8} {'occupancy':>10}")
    capped = [raster._capped_kernel(which, regs).module for regs in (64, 80) for which in ("triangles", "count", "count_and_draw", "box")]
    with tempfile.TemporaryDirectory() as tmp:
        for module in (geometry, raster, normals, events, *capped):
            for path in wp.compile_aot_module(module, arch=args.arch, module_dir=tmp, use_ptx=False):
                for name, r in sorted(kernel_resources(Path(path).read_bytes()).items()):
                    per_thread = -(-r["regs"] // 8) * 8
                    blocks = min(65536 // (256 * per_thread), 8)
                    short = name.split("_cuda_kernel")[0].rsplit("_", 1)[0]
                    print(f"{short:<40} {r['regs']:>5} {r.get('frame', 0):>8} {blocks * 256 / 2048:>9.0%}")


if __name__ == "__main__":
    main()
