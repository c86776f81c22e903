/* A plant linked to the real ImageStreamIO library, for tests/test_isio_loop.py.
 *
 *   isio_plant WFS_NAME DM_NAME N N_FRAMES
 *
 * Creates the WFS and DM streams (N float32 values each) in $MILK_SHM_DIR, waits for a reader
 * (the controller) to claim a WFS semaphore, then for each frame writes s = phi(t) - u, the
 * slow disturbance minus the last command, and waits on a DM semaphore for the next command.
 * Prints JSON: the disturbance's RMS, the residual RMS over the second half, frames answered. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include "ImageStreamIO.h"

static int create(IMAGE* im, const char* name, uint32_t n) {
  uint32_t size[1] = {n};
  memset(im, 0, sizeof *im);
  return ImageStreamIO_createIm_gpu(im, name, 1, size, _DATATYPE_FLOAT, -1, 1, 10, 0, MATH_DATA, 0);
}

int main(int argc, char** argv) {
  if (argc != 5) return 2;
  const uint32_t n = (uint32_t)atoi(argv[3]);
  const long frames = atol(argv[4]);
  IMAGE wfs, dm;
  if (create(&dm, argv[2], n) != IMAGESTREAMIO_SUCCESS || create(&wfs, argv[1], n) != IMAGESTREAMIO_SUCCESS)
    return 3;
  /* The controller claims a WFS semaphore (semReadPID) when it starts. */
  int ready = 0;
  for (int k = 0; k < 4000 && !ready; ++k) {
    for (int i = 0; i < wfs.md->sem; ++i)
      if (wfs.semReadPID[i] > 0 && wfs.semReadPID[i] != getpid()) ready = 1;
    if (!ready) usleep(5000);
  }
  if (!ready) return 4;
  const int dm_sem = ImageStreamIO_getsemwaitindex(&dm, 0);
  if (dm_sem < 0) return 5;
  float* u = calloc(n, sizeof(float));
  double sum_open = 0, sum_closed = 0;
  long answered = 0, closed_count = 0;
  for (long t = 0; t < frames; ++t) {
    const uint64_t before = dm.md->cnt0;
    wfs.md->write = 1;
    for (uint32_t i = 0; i < n; ++i) {
      const double phi = 100.0 * sin(2 * M_PI * (double)t / (150.0 + 7.3 * i) + 0.37 * i);
      const float s = (float)phi - u[i];
      wfs.array.F[i] = s;
      sum_open += phi * phi;
      if (t >= frames / 2) sum_closed += (double)s * s, ++closed_count;
    }
    ImageStreamIO_UpdateIm(&wfs);
    struct timespec deadline;
    clock_gettime(CLOCK_REALTIME, &deadline);
    deadline.tv_nsec += 500000000L;
    if (deadline.tv_nsec >= 1000000000L) deadline.tv_sec += 1, deadline.tv_nsec -= 1000000000L;
    while (dm.md->cnt0 == before && ImageStreamIO_semtimedwait(&dm, dm_sem, &deadline) == 0) {
    }
    if (dm.md->cnt0 != before) {
      ++answered;
      memcpy(u, dm.array.F, n * sizeof(float));
    }
  }
  printf("{\"rms_open\": %g, \"rms_closed\": %g, \"frames_answered\": %ld}\n",
         sqrt(sum_open / ((double)frames * n)), sqrt(sum_closed / (double)closed_count), answered);
  free(u);
  ImageStreamIO_closeIm(&wfs);
  ImageStreamIO_closeIm(&dm);
  return 0;
}
