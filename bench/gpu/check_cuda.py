#!/usr/bin/env python3
"""Compiles the hand-written CUDA texts without a GPU: NVRTC, as cubecl does on the device
(--gpu-architecture=sm_90a -lineinfo), then ptxas -v for each entry point's registers, spills and
shared memory. Fails on a compile error, a register spill, or an attention kernel whose registers
break the split planner's assumption of ATTN_CTAS_PER_SM resident CTAs per multiprocessor.

NVRTC and ptxas come from NVIDIA's PyPI wheels (CUDA 12.9: the device runs CUDA 13.0's NVRTC,
whose register counts matched 12.9's on the attention kernel, 219, on 2026-12-13), downloaded once
into the cache directory. The texts come from `cuda-texts DIR` (reflex-kernels' bin).

    python3 bench/gpu/check_cuda.py [--texts DIR] [--cache DIR] [--cubecl]

Without --texts it builds the workspace's bins and tests (debug, CPU: what `cargo test --workspace`
built) and runs cuda-texts. With --cubecl (local, not CI) --texts must be the output of a cuda-texts
built with the `cuda` feature, whose `cubecl_*.cu` texts (cubecl kernels' CUDA C++) include CUDA's
headers: the CUDA runtime wheel is fetched for them too. Exit status: 0 all texts fit, 1 a text failed, 3 the wheels could not be fetched
(no check ran; .ci/run warns and goes on).
"""
import argparse
import ctypes
import glob
import json
import os
import re
import subprocess
import sys
import tempfile
import zipfile

WHEELS = ["nvidia-cuda-nvrtc-cu12==12.9.86", "nvidia-cuda-nvcc-cu12==12.9.86"]
RUNTIME_WHEEL = "nvidia-cuda-runtime-cu12==12.9.79"  # headers only, for --cubecl
ARCH = "sm_90a"
REGISTERS_PER_SM = 65536
ATTN_THREADS = 128
ATTN_CTAS_PER_SM = 2  # reflex_kernels::tc_plan::ATTN_CTAS_PER_SM


def fetch(cache):
    """Paths of libnvrtc and ptxas, downloading and unpacking the wheels when absent."""
    lib = glob.glob(os.path.join(cache, "nvidia/cuda_nvrtc/lib/libnvrtc.so.*"))
    ptxas = os.path.join(cache, "nvidia/cuda_nvcc/bin/ptxas")
    if not lib or not os.path.exists(ptxas):
        os.makedirs(cache, exist_ok=True)
        wheels = os.path.join(cache, "wheels")
        got = subprocess.run([sys.executable, "-m", "pip", "download", "-q", "--no-deps",
                              "--only-binary=:all:", "--platform", "manylinux2010_x86_64",
                              "-d", wheels] + WHEELS)
        if got.returncode:
            print("check_cuda.py: could not download " + " ".join(WHEELS), file=sys.stderr)
            sys.exit(3)
        for w in glob.glob(os.path.join(wheels, "*.whl")):
            zipfile.ZipFile(w).extractall(cache)
        lib = glob.glob(os.path.join(cache, "nvidia/cuda_nvrtc/lib/libnvrtc.so.*"))
        os.chmod(ptxas, 0o755)
    return sorted(lib)[0], ptxas


def fetch_headers(cache):
    """The include directory of CUDA's runtime headers (cuda_bf16.h, which cubecl's CUDA C++
    includes), downloading the runtime wheel when absent."""
    inc = os.path.join(cache, "nvidia/cuda_runtime/include")
    if not os.path.exists(os.path.join(inc, "cuda_bf16.h")):
        wheels = os.path.join(cache, "wheels")
        got = subprocess.run([sys.executable, "-m", "pip", "download", "-q", "--no-deps",
                              "--only-binary=:all:", "--platform", "manylinux2014_x86_64",
                              "-d", wheels, RUNTIME_WHEEL])
        if got.returncode:
            print("check_cuda.py: could not download " + RUNTIME_WHEEL, file=sys.stderr)
            sys.exit(3)
        for w in glob.glob(os.path.join(wheels, "nvidia_cuda_runtime*.whl")):
            zipfile.ZipFile(w).extractall(cache)
    return inc


def nvrtc_ptx(nvrtc, source, name, includes=()):
    """(ptx, None) or (None, the compiler's log)."""
    prog = ctypes.c_void_p()
    if nvrtc.nvrtcCreateProgram(ctypes.byref(prog), source.encode(), name.encode(), 0, None, None):
        return None, "nvrtcCreateProgram failed"
    opts = [f"--gpu-architecture={ARCH}".encode(), b"-lineinfo"]
    opts += [f"-I{d}".encode() for d in includes]
    rc = nvrtc.nvrtcCompileProgram(prog, len(opts), (ctypes.c_char_p * len(opts))(*opts))
    size = ctypes.c_size_t()
    nvrtc.nvrtcGetProgramLogSize(prog, ctypes.byref(size))
    log = ctypes.create_string_buffer(size.value)
    nvrtc.nvrtcGetProgramLog(prog, log)
    if rc:
        return None, log.value.decode(errors="replace")
    nvrtc.nvrtcGetPTXSize(prog, ctypes.byref(size))
    ptx = ctypes.create_string_buffer(size.value)
    nvrtc.nvrtcGetPTX(prog, ptx)
    return ptx.value.decode(), None


def ptxas_info(ptxas, ptx, tmp):
    """{entry: (registers, spill store bytes, shared bytes)}, or raises with ptxas's output."""
    path = os.path.join(tmp, "k.ptx")
    with open(path, "w") as f:
        f.write(ptx)
    r = subprocess.run([ptxas, f"-arch={ARCH}", "-v", path, "-o", os.path.join(tmp, "k.cubin")],
                       capture_output=True, text=True)
    if r.returncode:
        raise RuntimeError(r.stderr)
    info, entry = {}, None
    for line in r.stderr.splitlines():
        m = re.search(r"Compiling entry function '(\w+)'", line)
        if m:
            entry = m.group(1)
        m = re.search(r"(\d+) bytes spill stores", line)
        if m and entry:
            info.setdefault(entry, [0, 0, 0])[1] = int(m.group(1))
        m = re.search(r"Used (\d+) registers(?:.*?(\d+) bytes smem)?", line)
        if m and entry:
            e = info.setdefault(entry, [0, 0, 0])
            e[0] = int(m.group(1))
            e[2] = int(m.group(2) or 0)
    return info


def cuda_texts_bin():
    """Builds the workspace's binaries (debug, CPU) and returns cuda-texts' path. The whole
    workspace with its tests, not `-p reflex-kernels` nor `--bins` alone: only then are the
    features resolved as for `cargo test --workspace` (dev-dependencies add some), so the
    dependencies that step built are reused (otherwise burn is rebuilt, about 6 minutes in CI)."""
    subprocess.run(["cargo", "build", "-q", "--workspace", "--bins", "--tests", "--locked"],
                   check=True)
    meta = subprocess.run(["cargo", "metadata", "-q", "--format-version", "1", "--no-deps"],
                          check=True, capture_output=True, text=True)
    return os.path.join(json.loads(meta.stdout)["target_directory"], "debug", "cuda-texts")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--texts", help="the directory cuda-texts wrote (default: run it)")
    ap.add_argument("--cache", default=os.path.expanduser("~/.cache/reflex-nvrtc"))
    ap.add_argument("--cubecl", action="store_true",
                    help="also compile cubecl_*.cu texts, with CUDA's headers (local check)")
    args = ap.parse_args()
    lib, ptxas = fetch(args.cache)
    nvrtc = ctypes.CDLL(lib)
    includes = [fetch_headers(args.cache)] if args.cubecl else []
    with tempfile.TemporaryDirectory() as tmp:
        texts = args.texts
        if texts is None:
            texts = os.path.join(tmp, "texts")
            subprocess.run([cuda_texts_bin(), texts], check=True)
        failures = []
        print(f"| text | entry | registers | spill bytes | shared bytes |\n|---|---|---|---|---|")
        for path in sorted(glob.glob(os.path.join(texts, "*.cu"))):
            name = os.path.basename(path)[:-3]
            if name.startswith("cubecl_") and not includes:
                continue
            ptx, log = nvrtc_ptx(nvrtc, open(path).read(), name + ".cu", includes)
            if ptx is None:
                failures.append(f"{name}: NVRTC failed:\n{log}")
                continue
            try:
                info = ptxas_info(ptxas, ptx, tmp)
            except RuntimeError as e:
                failures.append(f"{name}: ptxas failed:\n{e}")
                continue
            for entry, (regs, spill, smem) in sorted(info.items()):
                print(f"| {name} | {entry} | {regs} | {spill} | {smem} |")
                if spill:
                    failures.append(f"{name}/{entry}: {spill} bytes of register spills")
                if entry.startswith("reflex_attn_tc"):
                    # Registers go per warp in units of 256: what one thread uses, rounded up to 8.
                    per_cta = -(-regs // 8) * 8 * ATTN_THREADS
                    if per_cta * ATTN_CTAS_PER_SM > REGISTERS_PER_SM:
                        failures.append(f"{name}/{entry}: {regs} registers leave room for fewer "
                                        f"than {ATTN_CTAS_PER_SM} CTAs per SM")
    if failures:
        print("\n".join(["", "FAILED:"] + failures), file=sys.stderr)
        sys.exit(1)
    print("\nall texts compile without spills")


if __name__ == "__main__":
    main()
