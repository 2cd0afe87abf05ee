/*
 * fake_v4l.c: an LD_PRELOAD shim that backs a fake V4L2 capture node with
 * memory, so the unchanged `v4l` crate (and lamina-driver-v4l on top of it)
 * can stream in a test on a machine with no /dev/video* and no
 * v4l2loopback (tests/shim.rs builds it with cc and runs a test under it).
 *
 * Written by hand because no packaged tool fakes a V4L2 device without a
 * kernel module (v4l2loopback, vivid). It intercepts open/open64/close,
 * ioctl and syscall(SYS_ioctl, ...) (the v4l crate calls ioctl through
 * syscall()), mmap/mmap64 and poll for the one fake path; everything else
 * goes to libc.
 *
 * Emulated: QUERYCAP, ENUM_FMT (Y16, GREY), G/S/TRY_FMT (an unsupported
 * pixel format is replaced by Y16, as real drivers do), REQBUFS, QUERYBUF,
 * QBUF, DQBUF (sequence + CLOCK_MONOTONIC start-of-exposure timestamp),
 * STREAMON/OFF, G/S_CTRL, QUERY_EXT_CTRL, G/S_EXT_CTRLS for EXPOSURE_AUTO,
 * EXPOSURE_ABSOLUTE (1..5000) and GAIN (0..255). Buffers are memfds, so the
 * application's mmap shares pages with the shim's own mapping.
 *
 * Environment:
 *   LAMINA_FAKE_V4L_PATH  the fake node (default /dev/video0)
 *   LAMINA_FAKE_V4L_SKIP  if N > 0, the sequence skips one number after
 *                         every N frames (a lost frame)
 *
 * Pixel (x, y) of the frame with sequence s is (s * 1000 + y * width + x)
 * mod 2^16 in Y16, (s + x + y) mod 256 in GREY.
 *
 * Single-threaded use only (one device thread), like a V4L2 fd in lamina.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <errno.h>
#include <fcntl.h>
#include <linux/videodev2.h>
#include <poll.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/eventfd.h>
#include <sys/ioctl.h>
#include <sys/mman.h>
#include <sys/syscall.h>
#include <time.h>
#include <unistd.h>

#define MAX_BUFFERS 8
#define PAGE 4096

struct buffer {
  int memfd;
  uint8_t *mem;
  size_t length;
  int queued;     /* queued by the application, waiting to be filled */
  long order;     /* queue order */
  int dequeued;
};

static struct {
  int fd;
  uint32_t width, height, pixelformat;
  struct buffer bufs[MAX_BUFFERS];
  unsigned nbufs;
  int streaming;
  uint32_t sequence, frames;
  long next_order;
  int32_t exposure_auto, exposure, gain;
} dev = {.fd = -1, .width = 64, .height = 48, .pixelformat = V4L2_PIX_FMT_Y16,
         .exposure_auto = 3, .exposure = 100, .gain = 16};

static const char *fake_path(void) {
  const char *p = getenv("LAMINA_FAKE_V4L_PATH");
  return p && *p ? p : "/dev/video0";
}

static int is_fake(long fd) { return dev.fd >= 0 && fd == dev.fd; }

#define REAL(ret, name, ...)                                  \
  static ret (*real_##name)(__VA_ARGS__);                     \
  if (!real_##name) real_##name = dlsym(RTLD_NEXT, #name);

static int fail(int e) {
  errno = e;
  return -1;
}

static uint32_t bpp(void) { return dev.pixelformat == V4L2_PIX_FMT_GREY ? 1 : 2; }
static uint32_t image_size(void) { return dev.width * dev.height * bpp(); }

static void free_buffers(void) {
  for (unsigned i = 0; i < dev.nbufs; i++) {
    munmap(dev.bufs[i].mem, dev.bufs[i].length);
    REAL(int, close, int);
    real_close(dev.bufs[i].memfd);
  }
  memset(dev.bufs, 0, sizeof dev.bufs);
  dev.nbufs = 0;
}

static void fill_format(struct v4l2_format *f) {
  f->fmt.pix.width = dev.width;
  f->fmt.pix.height = dev.height;
  f->fmt.pix.pixelformat = dev.pixelformat;
  f->fmt.pix.field = V4L2_FIELD_NONE;
  f->fmt.pix.bytesperline = dev.width * bpp();
  f->fmt.pix.sizeimage = image_size();
  f->fmt.pix.colorspace = V4L2_COLORSPACE_RAW;
}

static int32_t *control(uint32_t id, int32_t *min, int32_t *max) {
  switch (id) {
    case V4L2_CID_EXPOSURE_AUTO: *min = 0; *max = 3; return &dev.exposure_auto;
    case V4L2_CID_EXPOSURE_ABSOLUTE: *min = 1; *max = 5000; return &dev.exposure;
    case V4L2_CID_GAIN: *min = 0; *max = 255; return &dev.gain;
    default: return NULL;
  }
}

static int set_control(uint32_t id, int64_t value) {
  int32_t min, max, *c = control(id, &min, &max);
  if (!c) return fail(EINVAL);
  if (value < min) value = min;
  if (value > max) value = max;
  *c = (int32_t)value;
  return 0;
}

static void fill_frame(struct buffer *b) {
  uint32_t s = dev.sequence;
  for (uint32_t y = 0; y < dev.height; y++)
    for (uint32_t x = 0; x < dev.width; x++) {
      if (bpp() == 1) {
        b->mem[y * dev.width + x] = (uint8_t)(s + x + y);
      } else {
        uint16_t v = (uint16_t)(s * 1000u + y * dev.width + x);
        b->mem[(y * dev.width + x) * 2] = (uint8_t)v;
        b->mem[(y * dev.width + x) * 2 + 1] = (uint8_t)(v >> 8);
      }
    }
}

static int fake_ioctl(unsigned long req, void *arg) {
  switch (req) {
    case VIDIOC_QUERYCAP: {
      struct v4l2_capability *c = arg;
      memset(c, 0, sizeof *c);
      strcpy((char *)c->driver, "lamina-fake");
      strcpy((char *)c->card, "lamina fake mono camera");
      strcpy((char *)c->bus_info, "platform:lamina-fake");
      c->version = 0x060100;
      c->device_caps = V4L2_CAP_VIDEO_CAPTURE | V4L2_CAP_STREAMING;
      c->capabilities = c->device_caps | V4L2_CAP_DEVICE_CAPS;
      return 0;
    }
    case VIDIOC_ENUM_FMT: {
      struct v4l2_fmtdesc *d = arg;
      static const uint32_t formats[] = {V4L2_PIX_FMT_Y16, V4L2_PIX_FMT_GREY};
      if (d->type != V4L2_BUF_TYPE_VIDEO_CAPTURE || d->index >= 2) return fail(EINVAL);
      uint32_t index = d->index, type = d->type;
      memset(d, 0, sizeof *d);
      d->index = index;
      d->type = type;
      d->pixelformat = formats[index];
      strcpy((char *)d->description, index == 0 ? "16-bit Greyscale" : "8-bit Greyscale");
      return 0;
    }
    case VIDIOC_G_FMT:
    case VIDIOC_S_FMT:
    case VIDIOC_TRY_FMT: {
      struct v4l2_format *f = arg;
      if (f->type != V4L2_BUF_TYPE_VIDEO_CAPTURE) return fail(EINVAL);
      if (req != VIDIOC_G_FMT) {
        if (req == VIDIOC_S_FMT && dev.nbufs) return fail(EBUSY);
        uint32_t pf = f->fmt.pix.pixelformat;
        uint32_t w = f->fmt.pix.width, h = f->fmt.pix.height;
        if (w < 8) w = 8;
        if (w > 1024) w = 1024;
        if (h < 8) h = 8;
        if (h > 1024) h = 1024;
        if (req == VIDIOC_S_FMT) {
          dev.pixelformat = (pf == V4L2_PIX_FMT_GREY) ? pf : V4L2_PIX_FMT_Y16;
          dev.width = w;
          dev.height = h;
        }
      }
      memset(&f->fmt, 0, sizeof f->fmt);
      fill_format(f);
      return 0;
    }
    case VIDIOC_REQBUFS: {
      struct v4l2_requestbuffers *r = arg;
      if (r->type != V4L2_BUF_TYPE_VIDEO_CAPTURE || r->memory != V4L2_MEMORY_MMAP) return fail(EINVAL);
      if (dev.streaming) return fail(EBUSY);
      free_buffers();
      unsigned n = r->count > MAX_BUFFERS ? MAX_BUFFERS : r->count;
      size_t len = (image_size() + PAGE - 1) / PAGE * PAGE;
      for (unsigned i = 0; i < n; i++) {
        int m = memfd_create("lamina-fake-v4l", MFD_CLOEXEC);
        if (m < 0 || ftruncate(m, (off_t)len) < 0) return fail(ENOMEM);
        void *p = mmap(NULL, len, PROT_READ | PROT_WRITE, MAP_SHARED, m, 0);
        if (p == MAP_FAILED) return fail(ENOMEM);
        dev.bufs[i] = (struct buffer){.memfd = m, .mem = p, .length = len};
      }
      dev.nbufs = n;
      r->count = n;
      return 0;
    }
    case VIDIOC_QUERYBUF:
    case VIDIOC_QBUF:
    case VIDIOC_DQBUF: {
      struct v4l2_buffer *b = arg;
      if (b->type != V4L2_BUF_TYPE_VIDEO_CAPTURE || b->memory != V4L2_MEMORY_MMAP) return fail(EINVAL);
      if (req == VIDIOC_DQBUF) {
        struct buffer *oldest = NULL;
        unsigned index = 0;
        for (unsigned i = 0; i < dev.nbufs; i++)
          if (dev.bufs[i].queued && (!oldest || dev.bufs[i].order < oldest->order)) {
            oldest = &dev.bufs[i];
            index = i;
          }
        if (!dev.streaming || !oldest) return fail(EAGAIN);
        const char *skip = getenv("LAMINA_FAKE_V4L_SKIP");
        long every = skip ? atol(skip) : 0;
        if (every > 0 && dev.frames > 0 && dev.frames % every == 0) dev.sequence++;
        fill_frame(oldest);
        struct timespec now;
        clock_gettime(CLOCK_MONOTONIC, &now);
        oldest->queued = 0;
        memset(b, 0, sizeof *b);
        b->index = index;
        b->type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
        b->memory = V4L2_MEMORY_MMAP;
        b->bytesused = image_size();
        b->length = (uint32_t)oldest->length;
        b->m.offset = index * PAGE;
        b->field = V4L2_FIELD_NONE;
        b->sequence = dev.sequence++;
        b->timestamp.tv_sec = now.tv_sec;
        b->timestamp.tv_usec = now.tv_nsec / 1000;
        b->flags = V4L2_BUF_FLAG_MAPPED | V4L2_BUF_FLAG_DONE |
                   V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC | V4L2_BUF_FLAG_TSTAMP_SRC_SOE;
        dev.frames++;
        return 0;
      }
      if (b->index >= dev.nbufs) return fail(EINVAL);
      struct buffer *buf = &dev.bufs[b->index];
      if (req == VIDIOC_QBUF) {
        if (buf->queued) return fail(EINVAL);
        buf->queued = 1;
        buf->order = dev.next_order++;
      }
      b->length = (uint32_t)buf->length;
      b->m.offset = b->index * PAGE;
      b->flags = V4L2_BUF_FLAG_MAPPED | (buf->queued ? V4L2_BUF_FLAG_QUEUED : 0);
      return 0;
    }
    case VIDIOC_STREAMON:
    case VIDIOC_STREAMOFF: {
      if (*(int *)arg != V4L2_BUF_TYPE_VIDEO_CAPTURE) return fail(EINVAL);
      if (req == VIDIOC_STREAMON) {
        if (!dev.nbufs) return fail(EINVAL);
        dev.streaming = 1;
      } else {
        dev.streaming = 0;
        for (unsigned i = 0; i < dev.nbufs; i++) dev.bufs[i].queued = 0;
      }
      return 0;
    }
    case VIDIOC_G_CTRL:
    case VIDIOC_S_CTRL: {
      struct v4l2_control *c = arg;
      int32_t min, max, *v = control(c->id, &min, &max);
      if (!v) return fail(EINVAL);
      if (req == VIDIOC_S_CTRL) return set_control(c->id, c->value);
      c->value = *v;
      return 0;
    }
    case VIDIOC_QUERY_EXT_CTRL: {
      struct v4l2_query_ext_ctrl *q = arg;
      int32_t min, max, *v = control(q->id, &min, &max);
      if (!v) return fail(EINVAL);
      uint32_t id = q->id;
      memset(q, 0, sizeof *q);
      q->id = id;
      q->type = id == V4L2_CID_EXPOSURE_AUTO ? V4L2_CTRL_TYPE_MENU : V4L2_CTRL_TYPE_INTEGER;
      strcpy(q->name, id == V4L2_CID_GAIN ? "Gain" : "Exposure");
      q->minimum = min;
      q->maximum = max;
      q->step = 1;
      q->default_value = *v;
      q->elem_size = 4;
      q->elems = 1;
      q->nr_of_dims = 0;
      return 0;
    }
    case VIDIOC_G_EXT_CTRLS:
    case VIDIOC_S_EXT_CTRLS: {
      struct v4l2_ext_controls *cs = arg;
      for (uint32_t i = 0; i < cs->count; i++) {
        struct v4l2_ext_control *c = &cs->controls[i];
        int32_t min, max, *v = control(c->id, &min, &max);
        if (!v) {
          cs->error_idx = i;
          return fail(EINVAL);
        }
        if (req == VIDIOC_S_EXT_CTRLS) {
          set_control(c->id, c->value);
        } else {
          c->value64 = 0;
          c->value = *v;
        }
      }
      return 0;
    }
    default:
      return fail(ENOTTY);
  }
}

static int open_fake(void) {
  if (dev.fd >= 0) return fail(EBUSY);
  dev.fd = eventfd(0, EFD_CLOEXEC | EFD_NONBLOCK);
  return dev.fd;
}

int open(const char *path, int flags, ...) {
  va_list ap;
  va_start(ap, flags);
  mode_t mode = (flags & (O_CREAT | O_TMPFILE)) ? va_arg(ap, mode_t) : 0;
  va_end(ap);
  if (strcmp(path, fake_path()) == 0) return open_fake();
  REAL(int, open, const char *, int, ...);
  return real_open(path, flags, mode);
}

int open64(const char *path, int flags, ...) {
  va_list ap;
  va_start(ap, flags);
  mode_t mode = (flags & (O_CREAT | O_TMPFILE)) ? va_arg(ap, mode_t) : 0;
  va_end(ap);
  if (strcmp(path, fake_path()) == 0) return open_fake();
  REAL(int, open64, const char *, int, ...);
  return real_open64(path, flags, mode);
}

int close(int fd) {
  REAL(int, close, int);
  if (is_fake(fd)) {
    dev.streaming = 0;
    free_buffers();
    dev.fd = -1;
  }
  return real_close(fd);
}

int ioctl(int fd, unsigned long req, ...) {
  va_list ap;
  va_start(ap, req);
  void *arg = va_arg(ap, void *);
  va_end(ap);
  if (is_fake(fd)) return fake_ioctl(req, arg);
  REAL(int, ioctl, int, unsigned long, ...);
  return real_ioctl(fd, req, arg);
}

long syscall(long number, ...) {
  va_list ap;
  va_start(ap, number);
  long a[6];
  for (int i = 0; i < 6; i++) a[i] = va_arg(ap, long);
  va_end(ap);
  if (number == SYS_ioctl && is_fake(a[0])) return fake_ioctl((unsigned long)a[1], (void *)a[2]);
  REAL(long, syscall, long, ...);
  return real_syscall(number, a[0], a[1], a[2], a[3], a[4], a[5]);
}

static void *map_fake(void *addr, size_t len, int prot, int flags, off_t off) {
  unsigned index = (unsigned)(off / PAGE);
  if (off % PAGE || index >= dev.nbufs || len > dev.bufs[index].length) {
    errno = EINVAL;
    return MAP_FAILED;
  }
  REAL(void *, mmap, void *, size_t, int, int, int, off_t);
  return real_mmap(addr, len, prot, flags, dev.bufs[index].memfd, 0);
}

void *mmap(void *addr, size_t len, int prot, int flags, int fd, off_t off) {
  if (is_fake(fd)) return map_fake(addr, len, prot, flags, off);
  REAL(void *, mmap, void *, size_t, int, int, int, off_t);
  return real_mmap(addr, len, prot, flags, fd, off);
}

void *mmap64(void *addr, size_t len, int prot, int flags, int fd, off_t off) {
  return mmap(addr, len, prot, flags, fd, off);
}

int poll(struct pollfd *fds, nfds_t n, int timeout) {
  REAL(int, poll, struct pollfd *, nfds_t, int);
  for (nfds_t i = 0; i < n; i++) {
    if (!is_fake(fds[i].fd)) continue;
    int ready = 0;
    for (unsigned b = 0; b < dev.nbufs; b++) ready |= dev.streaming && dev.bufs[b].queued;
    if (ready) {
      fds[i].revents = (short)(fds[i].events & (POLLIN | POLLRDNORM));
      return 1;
    }
    /* Nothing to dequeue: wait out the timeout (bounded, like a camera
     * that stopped sending), then report no event. */
    fds[i].revents = 0;
    return real_poll(NULL, 0, timeout < 0 ? 1000 : timeout);
  }
  return real_poll(fds, n, timeout);
}
