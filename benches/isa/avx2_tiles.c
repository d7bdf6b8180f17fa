/* What the AVX2 instruction set allows for this runtime's GEMM tiles, from L1,
 * with no driver around them (benches/README.md, "What the measured peaks
 * allow"): the f32 6 x 16 FMA tile (the shape of the runtime's AVX2 f32 tile)
 * and the int8 4 x 16 / 6 x 16 tiles with the sign trick of
 * runtime/src/kernels/int8_x86.rs (vpsignb, vpmaddubsw, vpmaddwd, vpaddd:
 * 4 instructions per 32 multiply-adds), in multiply-adds per second, plus a
 * plain FMA-throughput loop (12 independent chains). x86_64 only:
 *
 *   cc -O3 -funroll-loops -mavx2 -mfma -o avx2_tiles benches/isa/avx2_tiles.c && ./avx2_tiles
 *
 * Each line is one round; compare the columns of one round (the same
 * moment of a shared machine), never against another machine's figures.
 */
#include <immintrin.h>
#include <stdio.h>
#include <stdint.h>
#include <time.h>
static double now(void){struct timespec t;clock_gettime(CLOCK_MONOTONIC,&t);return t.tv_sec+t.tv_nsec*1e-9;}
#define K4 64
static int8_t A[16][2*4*K4] __attribute__((aligned(64)));
static int8_t W[K4*64*4] __attribute__((aligned(64)));
static float Af[6][4*K4], Wf[4*K4][16];
static volatile int sink;
/* MR x 16 int8 tile as tile_avx2 (sign trick) */
#define TILE_I8(MR) \
static void tile_i8_##MR(const int8_t *a, int lda, const int8_t *w, int32_t *out){ \
  __m256i ones=_mm256_set1_epi16(1); __m256i acc[MR][2]; \
  for(int i=0;i<MR;i++){acc[i][0]=_mm256_setzero_si256();acc[i][1]=_mm256_setzero_si256();} \
  for(int k=0;k<K4;k++){ __m256i w0=_mm256_loadu_si256((const void*)(w+64*k)), w1=_mm256_loadu_si256((const void*)(w+64*k+32)); \
    for(int i=0;i<MR;i++){ const int8_t *r=a+i*lda+4*k; __m256i a4=_mm256_set1_epi32(*(const int32_t*)r), u=_mm256_set1_epi32(*(const int32_t*)(r+lda/2)); \
      acc[i][0]=_mm256_add_epi32(acc[i][0],_mm256_madd_epi16(_mm256_maddubs_epi16(u,_mm256_sign_epi8(w0,a4)),ones)); \
      acc[i][1]=_mm256_add_epi32(acc[i][1],_mm256_madd_epi16(_mm256_maddubs_epi16(u,_mm256_sign_epi8(w1,a4)),ones)); } } \
  for(int i=0;i<MR;i++){_mm256_storeu_si256((void*)(out+16*i),acc[i][0]);_mm256_storeu_si256((void*)(out+16*i+8),acc[i][1]);} }
TILE_I8(4)
TILE_I8(6)
/* 6 x 16 f32 FMA tile, A read in place, k steps */
static void tile_f32(float *out){
  __m256 acc[6][2]; for(int i=0;i<6;i++){acc[i][0]=_mm256_setzero_ps();acc[i][1]=_mm256_setzero_ps();}
  for(int k=0;k<4*K4;k++){ __m256 w0=_mm256_loadu_ps(Wf[k]), w1=_mm256_loadu_ps(Wf[k]+8);
    for(int i=0;i<6;i++){ __m256 a=_mm256_broadcast_ss(&Af[i][k]); acc[i][0]=_mm256_fmadd_ps(a,w0,acc[i][0]); acc[i][1]=_mm256_fmadd_ps(a,w1,acc[i][1]); } }
  for(int i=0;i<6;i++){_mm256_storeu_ps(out+16*i,acc[i][0]);_mm256_storeu_ps(out+16*i+8,acc[i][1]);} }

static double fma_peak(void){
  volatile float seed=1.0f;
  __m256 a[12]; __m256 x=_mm256_set1_ps(seed*0.999f), y=_mm256_set1_ps(seed*1e-7f);
  for(int i=0;i<12;i++) a[i]=_mm256_set1_ps(seed*i);
  long n=100000000L/12; double t0=now();
  for(long r=0;r<n;r++){
    for(int i=0;i<12;i++) a[i]=_mm256_fmadd_ps(a[i],x,y);
    __asm__ volatile(""::"x"(a[0]),"x"(a[1]),"x"(a[2]),"x"(a[3]),"x"(a[4]),"x"(a[5]));
  }
  double t1=now(); float s=0; for(int i=0;i<12;i++){float v[8];_mm256_storeu_ps(v,a[i]);s+=v[0];}
  sink+=(int)s;
  return (double)n*12*8/(t1-t0);
}
int main(void){
  for(int i=0;i<16;i++) for(int j=0;j<2*4*K4;j++) A[i][j]=(int8_t)((i*7+j*3)%100-50);
  for(int j=0;j<K4*64*4;j++) W[j]=(int8_t)((j*5)%200-100);
  for(int i=0;i<6;i++) for(int k=0;k<4*K4;k++) Af[i][k]=(float)(i+k)*1e-3f;
  for(int k=0;k<4*K4;k++) for(int j=0;j<16;j++) Wf[k][j]=(float)(k-j)*1e-3f;
  int32_t out[16*16]; float outf[16*6]; long R=2000000;
  for(int rep=0;rep<3;rep++){
  double t0=now(); for(long r=0;r<R;r++){ tile_f32(outf); sink+=(int)outf[r%96]; } double t1=now();
  double f=(double)R*6*16*4*K4/(t1-t0);
  t0=now(); for(long r=0;r<R;r++){ tile_i8_4(A[0],2*4*K4,W,out); sink+=out[r%64]; } t1=now();
  double q4=(double)R*4*16*4*K4/(t1-t0);
  t0=now(); for(long r=0;r<R;r++){ tile_i8_6(A[0],2*4*K4,W,out); sink+=out[r%96]; } t1=now();
  double q6=(double)R*6*16*4*K4/(t1-t0);
  double p=fma_peak();
  printf("FMA throughput %.1f GMAC/s | f32 6x16 tile %.1f GMAC/s (%.0f %% of FMA) | int8 4x16 %.1f (%.2fx the f32 tile) | int8 6x16 %.1f (%.2fx)\n",p/1e9,f/1e9,100*f/p,q4/1e9,q4/f,q6/1e9,q6/f);
  }
  return 0;
}
