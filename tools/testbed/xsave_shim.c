#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdarg.h>
#include <stdint.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/syscall.h>
#include <sys/types.h>
#include <sys/uio.h>
#include <unistd.h>

#define REQ_GETREGSET 0x4204
#define REQ_SETREGSET 0x4205
#define NOTE_X86_XSTATE 0x202
#define NSLOTS 4096
#define MAXSIZE 65536

typedef long (*ptrace_fn)(int, pid_t, void *, void *);
static size_t full;            /* host XSAVE area size; 0 until probed */
static uintptr_t keys[NSLOTS]; /* caller buffer address -> slot */
static unsigned char *arena;   /* NSLOTS full-size states, faulted in lazily */
static unsigned char scratch[MAXSIZE];

static long raw(int req, pid_t pid, void *addr, void *data)
{
    return syscall(SYS_ptrace, req, pid, addr, data);
}

static unsigned char *slot(uintptr_t key, int create)
{
    size_t i = (key >> 4) % NSLOTS;
    for (size_t n = 0; n < NSLOTS; n++, i = (i + 1) % NSLOTS) {
        if (keys[i] == key)
            return arena + i * full;
        if (keys[i] == 0) {
            if (!create)
                return NULL;
            keys[i] = key;
            return arena + i * full;
        }
    }
    return NULL;
}

long ptrace(int req, ...)
{
    static ptrace_fn real;
    va_list ap;
    va_start(ap, req);
    pid_t pid = va_arg(ap, pid_t);
    void *addr = va_arg(ap, void *);
    void *data = va_arg(ap, void *);
    va_end(ap);
    if (!real)
        real = (ptrace_fn)dlsym(RTLD_NEXT, "ptrace");
    if ((req != REQ_GETREGSET && req != REQ_SETREGSET) || (uintptr_t)addr != NOTE_X86_XSTATE)
        return real(req, pid, addr, data);
    struct iovec *iov = data;
    if (!full) {
        struct iovec probe = {scratch, sizeof scratch};
        if (raw(REQ_GETREGSET, pid, addr, &probe) < 0)
            return -1;
        full = probe.iov_len;
        arena = mmap(NULL, NSLOTS * full, PROT_READ | PROT_WRITE,
                     MAP_PRIVATE | MAP_ANONYMOUS | MAP_NORESERVE, -1, 0);
        if (arena == MAP_FAILED)
            arena = NULL;
    }
    if (!arena || full >= MAXSIZE || iov->iov_len >= full)
        return raw(req, pid, addr, data);
    size_t n = iov->iov_len;
    if (req == REQ_GETREGSET) {
        unsigned char *s = slot((uintptr_t)iov->iov_base, 1);
        struct iovec k = {s ? s : scratch, full};
        if (raw(req, pid, addr, &k) < 0)
            return -1;
        if (k.iov_len < n)
            n = k.iov_len;
        memcpy(iov->iov_base, k.iov_base, n);
        iov->iov_len = n;
        return 0;
    }
    unsigned char *s = slot((uintptr_t)iov->iov_base, 0);
    struct iovec k = {s ? s : scratch, full};
    if (!s && raw(REQ_GETREGSET, pid, addr, &k) < 0)
        return -1;
    memcpy(k.iov_base, iov->iov_base, n);
    k.iov_len = full;
    return raw(req, pid, addr, &k);
}
