/* Writes the golden ImageStreamIO stream files of tests/data/isio with the real library, and
 * prints the layout the compiler gave its structures (layout.json).
 *
 *   cc -O1 -I$ISIO make_golden.c -L$ISIO/build -lImageStreamIO -lpthread -o make_golden
 *   MILK_SHM_DIR=$PWD LD_LIBRARY_PATH=$ISIO/build ./make_golden > layout.json
 *
 * ISIO is a checkout of milk-org/ImageStreamIO (the commit is in README.md here). */
#include <stddef.h>
#include <stdio.h>
#include <string.h>

#include "ImageStreamIO.h"

#define FIELD(s, f) printf("    \"%s\": [%zu, %zu],\n", #f, offsetof(s, f), sizeof(((s*)0)->f))

static long section(const IMAGE* im, const void* p) { return (long)((const char*)p - (const char*)im->md); }

static void stream(const char* name, long naxis, uint32_t* size, uint8_t datatype, int nsem,
                   int nkw, int updates, int last) {
  IMAGE im;
  memset(&im, 0, sizeof im);
  if (ImageStreamIO_createIm_gpu(&im, name, naxis, size, datatype, -1, 1, nsem, nkw,
                                 MATH_DATA, 0) != IMAGESTREAMIO_SUCCESS) {
    fprintf(stderr, "create %s failed\n", name);
    return;
  }
  for (int u = 0; u < updates; ++u) {
    im.md->write = 1;
    for (uint64_t i = 0; i < im.md->nelement; ++i) {
      double v = 0.5 * (double)i - 3.0 + u;
      switch (datatype) {
        case _DATATYPE_FLOAT: im.array.F[i] = (float)v; break;
        case _DATATYPE_DOUBLE: im.array.D[i] = v; break;
        case _DATATYPE_INT16: im.array.SI16[i] = (int16_t)(2 * v); break;
        default: break;
      }
    }
    ImageStreamIO_UpdateIm(&im);
  }
  if (nkw > 0) { strcpy(im.kw[0].name, "GAIN"); im.kw[0].type = 'D'; im.kw[0].value.numf = 0.25; strcpy(im.kw[0].comment, "loop gain"); }
  if (nkw > 1) { strcpy(im.kw[1].name, "NSUB"); im.kw[1].type = 'L'; im.kw[1].value.numl = -42; }
  if (nkw > 2) { strcpy(im.kw[2].name, "MODE"); im.kw[2].type = 'S'; strcpy(im.kw[2].value.valstr, "closed"); }
  im.semReadPID[1] = 12345;  /* a reader that has claimed semaphore 1 */
  printf("  \"%s\": {\"memsize\": %lu, \"data\": %ld, \"kw\": %ld, \"semfile\": %ld, \"semlog\": %ld, "
         "\"semReadPID\": %ld, \"semWritePID\": %ld, \"semctrl\": %ld, \"semstatus\": %ld, "
         "\"streamproctrace\": %ld, \"circbuff_md\": %ld}%s\n",
         name, (unsigned long)im.memsize, section(&im, im.array.raw), section(&im, im.kw),
         section(&im, im.semfile), section(&im, im.semlog), section(&im, im.semReadPID),
         section(&im, im.semWritePID), section(&im, im.semctrl), section(&im, im.semstatus),
         section(&im, im.streamproctrace), section(&im, im.CircBuff_md), last ? "" : ",");
  ImageStreamIO_closeIm(&im);
}

int main(void) {
  printf("{\n  \"version\": \"%s\",\n  \"sizeof\": {\"IMAGE_METADATA\": %zu, \"IMAGE_KEYWORD\": %zu, "
         "\"sem_t\": %zu, \"STREAM_PROC_TRACE\": %zu, \"pid_t\": %zu, \"timespec\": %zu, \"ino_t\": %zu},\n",
         IMAGESTRUCT_VERSION, sizeof(IMAGE_METADATA), sizeof(IMAGE_KEYWORD), sizeof(sem_t),
         sizeof(STREAM_PROC_TRACE), sizeof(pid_t), sizeof(struct timespec), sizeof(ino_t));
  printf("  \"IMAGE_METADATA\": {\n");
  FIELD(IMAGE_METADATA, version); FIELD(IMAGE_METADATA, name); FIELD(IMAGE_METADATA, naxis);
  FIELD(IMAGE_METADATA, size); FIELD(IMAGE_METADATA, nelement); FIELD(IMAGE_METADATA, datatype);
  FIELD(IMAGE_METADATA, imagetype); FIELD(IMAGE_METADATA, creationtime);
  FIELD(IMAGE_METADATA, lastaccesstime); FIELD(IMAGE_METADATA, atime);
  FIELD(IMAGE_METADATA, writetime); FIELD(IMAGE_METADATA, creatorPID);
  FIELD(IMAGE_METADATA, ownerPID); FIELD(IMAGE_METADATA, shared); FIELD(IMAGE_METADATA, inode);
  FIELD(IMAGE_METADATA, location); FIELD(IMAGE_METADATA, status); FIELD(IMAGE_METADATA, flag);
  FIELD(IMAGE_METADATA, logflag); FIELD(IMAGE_METADATA, sem); FIELD(IMAGE_METADATA, NBproctrace);
  FIELD(IMAGE_METADATA, cnt0); FIELD(IMAGE_METADATA, cnt1); FIELD(IMAGE_METADATA, cnt2);
  FIELD(IMAGE_METADATA, write); FIELD(IMAGE_METADATA, NBkw); FIELD(IMAGE_METADATA, CBsize);
  FIELD(IMAGE_METADATA, CBindex); FIELD(IMAGE_METADATA, CBcycle);
  FIELD(IMAGE_METADATA, imdatamemsize);
  printf("    \"cudaMemHandle\": [%zu, %zu]\n  },\n", offsetof(IMAGE_METADATA, cudaMemHandle),
         sizeof(cudaIpcMemHandle_t));
  printf("  \"IMAGE_KEYWORD\": {\n");
  FIELD(IMAGE_KEYWORD, name); FIELD(IMAGE_KEYWORD, type); FIELD(IMAGE_KEYWORD, value);
  FIELD(IMAGE_KEYWORD, cnt);
  printf("    \"comment\": [%zu, %zu]\n  },\n  \"streams\": {\n", offsetof(IMAGE_KEYWORD, comment),
         sizeof(((IMAGE_KEYWORD*)0)->comment));
  uint32_t wfs[2] = {8, 6}, dm[1] = {50}, f64[1] = {12}, cam[2] = {4, 5};
  stream("aopg_wfs", 2, wfs, _DATATYPE_FLOAT, 10, 4, 2, 0);
  stream("aopg_dm", 1, dm, _DATATYPE_FLOAT, 10, 0, 1, 0);
  stream("aopg_f64", 1, f64, _DATATYPE_DOUBLE, 3, 1, 3, 0);
  stream("aopg_cam", 2, cam, _DATATYPE_INT16, 10, 2, 1, 1);
  printf("  }\n}\n");
  return 0;
}
