// How fast does this machine take an idle process's working set out of its caches? (issue 10 item 5: why a step
// after a pause is slower.) One pass over SIZE MiB (one read a cache line), after sleeping W ms, for W from 0 to
// 100; p50 over 60 rounds (20 from 50 ms). A working set the size of a step's weights (3 MiB: two decoder plans,
// the backbone, a head) shows what a step pays for a wait before it.
// gcc -O2 -o build/evict runtime/probes/evict.c && build/evict 3
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include <string.h>
static double now(){struct timespec t;clock_gettime(CLOCK_MONOTONIC,&t);return t.tv_sec*1e6+t.tv_nsec/1e3;}
static volatile double sink;
static int cmp(const void*a,const void*b){double x=*(double*)a,y=*(double*)b;return x<y?-1:x>y;}
int main(int argc,char**argv){
  long n=(long)(atof(argv[1])*1024*1024/8); double*b=malloc(n*8);memset(b,1,n*8);
  double ws[]={0,1,2,5,10,20,50,100};
  for(int j=0;j<8;j++){int R=ws[j]>=50?20:60;double t[60];
    for(int r=0;r<R;r++){ if(ws[j]>0){struct timespec s={(long)(ws[j]/1000),(long)(((long)(ws[j]*1000)%1000000)*1000)};nanosleep(&s,0);}
      double t0=now();double s=0;for(long i=0;i<n;i+=8)s+=b[i];sink=s;t[r]=now()-t0;}
    qsort(t,R,sizeof(double),cmp);printf("after %5.0f ms: pass p50 %6.1f us\n",ws[j],t[R/2]);}
}
