/* A CUPTI activity tracer loaded into any CUDA process by the driver (CUDA_INJECTION64_PATH):
 * every kernel (graph replays' nodes too), memcpy and memset with its GPU start/end timestamps,
 * plus the process's cuProfilerStart/Stop ranges on the same clock. Stands in for Nsight Systems,
 * which does not run on these machines (nsys wrote a .qdstrm it could not report), and for ncu,
 * which serialises kernels and so cannot see launch gaps.
 *
 *   gcc -shared -fPIC -O2 -I<cuda>/include -I<cupti>/include ktrace.c -o ktrace.so -L<cupti>/lib -lcupti -lpthread
 *   CUDA_INJECTION64_PATH=$PWD/ktrace.so KTRACE_OUT=trace.csv reflex bench ... --profile-chunk
 *
 * Output (CSV, one record a line; times in ns of CUPTI's clock):
 *   R,start,end                                    a profiler range (cuProfilerStart exit .. Stop entry)
 *   K,start,end,stream,graph_id,name_id,grid,block  a kernel (grid: gridX*gridY*gridZ; block: X*Y*Z)
 *   C,start,end,stream,bytes,copy_kind             a memcpy (CUpti_ActivityMemcpyKind)
 *   S,start,end,stream,bytes                       a memset
 *   N,name_id,name                                 kernel names, written at exit
 * bench/gpu/trace_profile.py reads it. */
#include <cupti.h>
#include <pthread.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define BUF_BYTES (8u << 20)
#define NAME_SLOTS 65536u

static FILE *out;
static pthread_mutex_t lock = PTHREAD_MUTEX_INITIALIZER;
static char *names[NAME_SLOTS]; /* open addressing on the name's text */
static unsigned name_count;
static uint64_t range_start;

static void die(const char *what, CUptiResult r) {
    const char *s = "?";
    cuptiGetResultString(r, &s);
    fprintf(stderr, "ktrace: %s: %s\n", what, s);
}

static unsigned name_id(const char *name) {
    if (!name) name = "<null>";
    uint64_t h = 1469598103934665603ull;
    for (const char *p = name; *p; p++) h = (h ^ (unsigned char)*p) * 1099511628211ull;
    for (unsigned i = 0; i < NAME_SLOTS; i++) {
        unsigned slot = (unsigned)((h + i) % NAME_SLOTS);
        if (!names[slot]) {
            if (name_count + 1 >= NAME_SLOTS) return NAME_SLOTS; /* table full: unnamed */
            names[slot] = strdup(name);
            name_count++;
            return slot;
        }
        if (strcmp(names[slot], name) == 0) return slot;
    }
    return NAME_SLOTS;
}

static void CUPTIAPI buffer_requested(uint8_t **buffer, size_t *size, size_t *max_records) {
    *buffer = aligned_alloc(8, BUF_BYTES);
    *size = *buffer ? BUF_BYTES : 0;
    *max_records = 0;
}

static void CUPTIAPI buffer_completed(CUcontext ctx, uint32_t stream, uint8_t *buffer, size_t size,
                                      size_t valid) {
    (void)ctx;
    (void)stream;
    (void)size;
    CUpti_Activity *rec = NULL;
    pthread_mutex_lock(&lock);
    while (cuptiActivityGetNextRecord(buffer, valid, &rec) == CUPTI_SUCCESS) {
        switch (rec->kind) {
        case CUPTI_ACTIVITY_KIND_KERNEL:
        case CUPTI_ACTIVITY_KIND_CONCURRENT_KERNEL: {
            const CUpti_ActivityKernel10 *k = (const CUpti_ActivityKernel10 *)rec;
            fprintf(out, "K,%llu,%llu,%u,%u,%u,%lld,%d\n", (unsigned long long)k->start,
                    (unsigned long long)k->end, k->streamId, k->graphId, name_id(k->name),
                    (long long)k->gridX * k->gridY * k->gridZ, k->blockX * k->blockY * k->blockZ);
            break;
        }
        case CUPTI_ACTIVITY_KIND_MEMCPY: {
            const CUpti_ActivityMemcpy6 *m = (const CUpti_ActivityMemcpy6 *)rec;
            fprintf(out, "C,%llu,%llu,%u,%llu,%u\n", (unsigned long long)m->start,
                    (unsigned long long)m->end, m->streamId, (unsigned long long)m->bytes,
                    (unsigned)m->copyKind);
            break;
        }
        case CUPTI_ACTIVITY_KIND_MEMSET: {
            const CUpti_ActivityMemset4 *m = (const CUpti_ActivityMemset4 *)rec;
            fprintf(out, "S,%llu,%llu,%u,%llu\n", (unsigned long long)m->start,
                    (unsigned long long)m->end, m->streamId, (unsigned long long)m->bytes);
            break;
        }
        default:
            break;
        }
    }
    size_t dropped = 0;
    if (cuptiActivityGetNumDroppedRecords(ctx, stream, &dropped) == CUPTI_SUCCESS && dropped)
        fprintf(stderr, "ktrace: %zu records dropped\n", dropped);
    pthread_mutex_unlock(&lock);
    free(buffer);
}

/* Ranges on the activity clock: opened when cuProfilerStart returns, closed when Stop is entered
 * (the bench reads the actions back inside the range, so its work has finished by then). */
static void CUPTIAPI on_driver_call(void *user, CUpti_CallbackDomain domain, CUpti_CallbackId id,
                                    const void *data) {
    (void)user;
    if (domain != CUPTI_CB_DOMAIN_DRIVER_API) return;
    const CUpti_CallbackData *cb = (const CUpti_CallbackData *)data;
    uint64_t now = 0;
    cuptiGetTimestamp(&now);
    if ((id == CUPTI_DRIVER_TRACE_CBID_cuLaunchKernel || id == CUPTI_DRIVER_TRACE_CBID_cuLaunchKernel_ptsz) &&
        cb->callbackSite == CUPTI_API_ENTER) {
        /* This tracer holds CUPTI's one subscriber slot, so reflex-kernels' stream probe (which
         * finds cubecl's stream for cuBLASLt the same way) cannot subscribe: hand it the stream of
         * its probe launch through the environment (src/cublas/stream.rs reads it). */
        if (cb->symbolName && strcmp(cb->symbolName, "reflex_stream_probe") == 0) {
            char v[32];
            snprintf(v, sizeof v, "%p", (void *)((const cuLaunchKernel_params *)cb->functionParams)->hStream);
            setenv("REFLEX_PROBED_CUDA_STREAM", v, 1);
        }
        return;
    }
    if (id == CUPTI_DRIVER_TRACE_CBID_cuProfilerStart && cb->callbackSite == CUPTI_API_EXIT) {
        range_start = now;
    } else if (id == CUPTI_DRIVER_TRACE_CBID_cuProfilerStop && cb->callbackSite == CUPTI_API_ENTER) {
        pthread_mutex_lock(&lock);
        fprintf(out, "R,%llu,%llu\n", (unsigned long long)range_start, (unsigned long long)now);
        pthread_mutex_unlock(&lock);
    }
}

static void finish(void) {
    cuptiActivityFlushAll(1);
    pthread_mutex_lock(&lock);
    for (unsigned i = 0; i < NAME_SLOTS; i++)
        if (names[i]) fprintf(out, "N,%u,\"%s\"\n", i, names[i]);
    fflush(out);
    pthread_mutex_unlock(&lock);
}

/* Called by the CUDA driver at initialisation when CUDA_INJECTION64_PATH names this library. */
int InitializeInjection(void) {
    const char *path = getenv("KTRACE_OUT");
    out = fopen(path ? path : "ktrace.csv", "w");
    if (!out) {
        perror("ktrace: KTRACE_OUT");
        return 0;
    }
    CUptiResult r;
    if ((r = cuptiActivityRegisterCallbacks(buffer_requested, buffer_completed)) != CUPTI_SUCCESS) {
        die("cuptiActivityRegisterCallbacks", r);
        return 0;
    }
    const CUpti_ActivityKind kinds[] = {CUPTI_ACTIVITY_KIND_CONCURRENT_KERNEL,
                                        CUPTI_ACTIVITY_KIND_MEMCPY, CUPTI_ACTIVITY_KIND_MEMSET};
    for (unsigned i = 0; i < sizeof kinds / sizeof kinds[0]; i++)
        if ((r = cuptiActivityEnable(kinds[i])) != CUPTI_SUCCESS) die("cuptiActivityEnable", r);
    CUpti_SubscriberHandle sub;
    if ((r = cuptiSubscribe(&sub, on_driver_call, NULL)) == CUPTI_SUCCESS) {
        cuptiEnableCallback(1, sub, CUPTI_CB_DOMAIN_DRIVER_API, CUPTI_DRIVER_TRACE_CBID_cuProfilerStart);
        cuptiEnableCallback(1, sub, CUPTI_CB_DOMAIN_DRIVER_API, CUPTI_DRIVER_TRACE_CBID_cuProfilerStop);
        cuptiEnableCallback(1, sub, CUPTI_CB_DOMAIN_DRIVER_API, CUPTI_DRIVER_TRACE_CBID_cuLaunchKernel);
        cuptiEnableCallback(1, sub, CUPTI_CB_DOMAIN_DRIVER_API, CUPTI_DRIVER_TRACE_CBID_cuLaunchKernel_ptsz);
    } else {
        die("cuptiSubscribe", r);
    }
    atexit(finish);
    return 1;
}
