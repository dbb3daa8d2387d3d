/*
 * floor_echo: the C floor of benchmarks/bench_floor.py -- answer every Encoder frame with a
 * precomputed ForceCommand frame, and do nothing else.
 *
 * Why C and why precomputed: the benchmark asks how far the controller is from the cheapest
 * possible user-space answer on the same socket API. The frames are built by the bench with the
 * project's codec (otsm_rt.codec.encode, packed by python-can's build_can_frame) and read from a
 * file: 256 struct can_frame, index (own alive counter << 4) | (answered Encoder counter). This
 * program never computes a CRC, so the wire format keeps one definition.
 *
 *   floor_echo --table FILE (--iface NAME --id ENCODER_ID | --fd N) [--prio P] [--shape S]
 *
 * --shape echo (default): one blocking read, one write -- the cheapest answer there is.
 * --shape controller: the system calls otsm_rt.lean makes per wake-up and nothing else -- poll
 * with a timeout, one non-blocking recvmmsg draining the queue with SO_TIMESTAMPNS stamps, one
 * clock_gettime (the freshness check's "now"), write of the answer to the newest frame, and the
 * clock read after it (the reaction-latency sample). The floor of a responder with the
 * controller's obligations: the bench's controller/C-shaped ratio is what Python itself costs.
 *
 * --iface/--id: a CAN_RAW socket bound to NAME with a kernel filter passing exactly the standard
 * data frame ENCODER_ID (hex or decimal). --fd N: use the inherited descriptor N instead (a
 * SOCK_SEQPACKET socketpair in the host tests: same read/write loop, no CAN needed).
 * --prio P > 0: SCHED_FIFO P and mlockall, as the controller does (a refusal only warns; the
 * bench reads the policy each process really got). Prints "ready" once the socket is set up;
 * exits 0 at end of input (read returns 0), 1 on a setup or read error.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <linux/can.h>
#include <linux/can/raw.h>
#include <net/if.h>
#include <sched.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <poll.h>
#include <sys/mman.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#define DRAIN 64

#define TABLE_LEN 256

static struct can_frame table[TABLE_LEN];

static int die(const char *what)
{
    fprintf(stderr, "floor_echo: %s: %s\n", what, strerror(errno));
    return 1;
}

static int load_table(const char *path)
{
    FILE *fh = fopen(path, "rb");
    if (fh == NULL)
        return die(path);
    size_t n = fread(table, sizeof(table[0]), TABLE_LEN, fh);
    int extra = fgetc(fh);
    fclose(fh);
    if (n != TABLE_LEN || extra != EOF) {
        fprintf(stderr, "floor_echo: %s: expected exactly %d frames of %zu bytes\n", path,
                TABLE_LEN, sizeof(table[0]));
        return 1;
    }
    return 0;
}

static int open_can(const char *iface, canid_t id)
{
    int s = socket(PF_CAN, SOCK_RAW, CAN_RAW);
    if (s < 0)
        return -die("socket(PF_CAN)");
    struct can_filter flt = {.can_id = id, .can_mask = CAN_SFF_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG};
    if (setsockopt(s, SOL_CAN_RAW, CAN_RAW_FILTER, &flt, sizeof(flt)) < 0)
        return -die("CAN_RAW_FILTER");
    struct sockaddr_can addr = {.can_family = AF_CAN, .can_ifindex = (int)if_nametoindex(iface)};
    if (addr.can_ifindex == 0)
        return -die(iface);
    if (bind(s, (struct sockaddr *)&addr, sizeof(addr)) < 0)
        return -die("bind");
    return s;
}

/* The lean path's system calls: poll, recvmmsg (drain, stamps), clock_gettime, write, clock. */
static int controller_shaped(int fd)
{
    static struct can_frame rx[DRAIN];
    static char ctl[DRAIN][64];
    struct iovec iov[DRAIN];
    struct mmsghdr mm[DRAIN];
    int one = 1;
    if (setsockopt(fd, SOL_SOCKET, SO_TIMESTAMPNS, &one, sizeof(one)) < 0)
        return die("SO_TIMESTAMPNS");
    memset(mm, 0, sizeof(mm));
    for (int i = 0; i < DRAIN; i++) {
        iov[i].iov_base = &rx[i];
        iov[i].iov_len = sizeof(rx[i]);
        mm[i].msg_hdr.msg_iov = &iov[i];
        mm[i].msg_hdr.msg_iovlen = 1;
        mm[i].msg_hdr.msg_control = ctl[i];
    }
    struct pollfd pfd = {.fd = fd, .events = POLLIN};
    struct timespec now;
    unsigned counter = 0;
    for (;;) {
        int r = poll(&pfd, 1, 10); /* the controller's timeout: its next deadline */
        if (r < 0) {
            if (errno == EINTR)
                continue;
            return die("poll");
        }
        if (r == 0)
            continue;
        for (int i = 0; i < DRAIN; i++)
            mm[i].msg_hdr.msg_controllen = sizeof(ctl[i]);
        int n = recvmmsg(fd, mm, DRAIN, MSG_DONTWAIT, NULL);
        if (n < 0) {
            if (errno == EAGAIN || errno == EINTR)
                continue;
            return die("recvmmsg");
        }
        if (n == 0 || mm[0].msg_len == 0)
            return 0;
        clock_gettime(CLOCK_MONOTONIC, &now);
        const struct can_frame *last = &rx[n - 1];
        if (mm[n - 1].msg_len != sizeof(*last))
            continue;
        const struct can_frame *tx = &table[(counter << 4) | (last->data[1] & 0x0F)];
        if (write(fd, tx, sizeof(*tx)) == (ssize_t)sizeof(*tx))
            counter = (counter + 1) & 0x0F;
        clock_gettime(CLOCK_MONOTONIC, &now);
    }
}

int main(int argc, char **argv)
{
    const char *path = NULL, *iface = NULL, *shape = "echo";
    long id = -1, prio = 0;
    int fd = -1;
    for (int i = 1; i + 1 < argc; i += 2) {
        if (!strcmp(argv[i], "--table"))
            path = argv[i + 1];
        else if (!strcmp(argv[i], "--iface"))
            iface = argv[i + 1];
        else if (!strcmp(argv[i], "--id"))
            id = strtol(argv[i + 1], NULL, 0);
        else if (!strcmp(argv[i], "--fd"))
            fd = atoi(argv[i + 1]);
        else if (!strcmp(argv[i], "--prio"))
            prio = strtol(argv[i + 1], NULL, 0);
        else if (!strcmp(argv[i], "--shape"))
            shape = argv[i + 1];
        else
            break;
    }
    if (path == NULL || (fd < 0 && (iface == NULL || id < 0 || id > CAN_SFF_MASK)) ||
        (strcmp(shape, "echo") && strcmp(shape, "controller"))) {
        fprintf(stderr, "usage: floor_echo --table FILE (--iface NAME --id ENCODER_ID | --fd N)"
                        " [--prio P] [--shape echo|controller]\n");
        return 2;
    }
    if (load_table(path))
        return 1;
    if (fd < 0 && (fd = open_can(iface, (canid_t)id)) < 0)
        return 1;
    if (prio > 0) { /* refused without privileges: warn and run anyway, as the controller */
        struct sched_param sp = {.sched_priority = (int)prio};
        if (sched_setscheduler(0, SCHED_FIFO, &sp) < 0)
            fprintf(stderr, "floor_echo: warning: SCHED_FIFO %ld: %s\n", prio, strerror(errno));
        if (mlockall(MCL_CURRENT | MCL_FUTURE) < 0)
            fprintf(stderr, "floor_echo: warning: mlockall: %s\n", strerror(errno));
    }
    printf("ready\n");
    fflush(stdout);
    if (!strcmp(shape, "controller"))
        return controller_shaped(fd);

    struct can_frame rx;
    unsigned counter = 0;
    for (;;) {
        ssize_t n = read(fd, &rx, sizeof(rx));
        if (n == 0)
            return 0;
        if (n < 0) {
            if (errno == EINTR)
                continue;
            return die("read");
        }
        if (n != (ssize_t)sizeof(rx))
            continue;
        const struct can_frame *tx = &table[(counter << 4) | (rx.data[1] & 0x0F)];
        if (write(fd, tx, sizeof(*tx)) == (ssize_t)sizeof(*tx))
            counter = (counter + 1) & 0x0F;
    }
}
