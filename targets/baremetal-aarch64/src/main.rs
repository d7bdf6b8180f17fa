//! `semradiff-bm-fw`: the tiny Sem-RaDiff pipeline as bare-metal firmware
//! for `aarch64-unknown-none`, run under
//! `qemu-system-aarch64 -M virt -cpu cortex-a72 -m 256M -nographic -nic none -semihosting -kernel FW`
//! (`cargo run --release --target aarch64-unknown-none`, `run.sh`).
//!
//! Boot (`_start` below): park every core but core 0; drop from EL2 to EL1
//! if started at EL2 (QEMU starts at EL1, many boards' loaders at EL2); set
//! SCTLR_EL1 (MMU and caches off, no alignment checks), install the
//! exception vectors, set the stack, enable FP/SIMD (CPACR_EL1.FPEN = 0b11:
//! the runtime computes in f32 with NEON), zero `.bss`, paint the stack (to
//! measure its use) and call `fw_main`. Output goes through Arm
//! semihosting (`hlt #0xf000`): SYS_WRITE0 for text, SYS_EXIT with
//! ADP_Stopped_ApplicationExit and the exit code (0 ok, 1 error, 3 CPU
//! exception, 101 panic) to stop QEMU.
//!
//! The assets (`assets/`, written by `make-assets.sh`) are embedded with
//! `include_bytes!`; the arena is a `static` whose size `ARENA_BYTES`
//! build.rs computed with the runtime's planner (`Pipeline::arena_bytes`,
//! no_std build), checked again at start-up. Memory map: `link.x`.
#![cfg_attr(target_os = "none", no_std, no_main)]
#![deny(unsafe_op_in_unsafe_fn)]

#[cfg(not(target_os = "none"))]
fn main() {
    eprintln!(
        "semradiff-bm-fw is bare-metal firmware: build it with \
         `cargo build --release --target aarch64-unknown-none` and run it with `run.sh`; \
         the host twin is `cargo run --release --features host --bin semradiff-bm-host -- digest`"
    );
    std::process::exit(2);
}

#[cfg(all(target_os = "none", not(target_arch = "aarch64")))]
compile_error!("this firmware boots an AArch64 core (aarch64-unknown-none); see targets/README.md for other boards");

#[cfg(all(target_os = "none", target_arch = "aarch64"))]
mod fw {
    use core::fmt::{self, Write};
    use core::panic::PanicInfo;
    use core::sync::atomic::{AtomicUsize, Ordering};

    use semradiff_baremetal_aarch64::{arena_bytes, blob_precision, run, Assets, Clock, FwError};
    use semradiff_runtime::arena::AlignedBuffer;

    /// `ARENA_BYTES` and `CUBE_DIMS`, computed by build.rs with the planner.
    mod plan {
        include!(concat!(env!("OUT_DIR"), "/plan.rs"));
    }

    // ------------------------------------------------------------ boot

    // Runs before any Rust code, on one core with interrupts masked: it only
    // writes system registers, `sp`, `.bss` (which no Rust code has seen yet)
    // and the stack region, all defined by link.x.
    core::arch::global_asm!(
        r#"
    .section .text.boot, "ax"
    .global _start
_start:
    mrs     x0, mpidr_el1
    and     x0, x0, #0xff
    cbnz    x0, .Lpark                  // only core 0 runs

    mrs     x0, CurrentEL
    ubfx    x0, x0, #2, #2
    cmp     x0, #2
    b.ne    .Lel1
    // EL2 -> EL1 (AArch64), no FP/SIMD traps at EL2, EL1 may read the counters.
    mov     x0, #(1 << 31)              // HCR_EL2.RW
    msr     hcr_el2, x0
    mov     x0, #3                      // CNTHCTL_EL2.EL1PCTEN | EL1PCEN
    msr     cnthctl_el2, x0
    msr     cntvoff_el2, xzr
    mov     x0, #0x33ff                 // CPTR_EL2: RES1 bits, TFP = 0
    msr     cptr_el2, x0
    msr     hstr_el2, xzr
    mov     x0, #0x3c5                  // SPSR_EL2: EL1h, DAIF masked
    msr     spsr_el2, x0
    adr     x0, .Lel1
    msr     elr_el2, x0
    eret

.Lel1:
    ldr     x0, =0x30d00800             // SCTLR_EL1: RES1 bits; MMU, caches, alignment checks off
    msr     sctlr_el1, x0
    ldr     x0, =__vectors
    msr     vbar_el1, x0
    ldr     x0, =__stack_top
    mov     sp, x0
    mov     x0, #(3 << 20)              // CPACR_EL1.FPEN = 0b11: FP/SIMD at EL1 and EL0
    msr     cpacr_el1, x0
    isb

    ldr     x0, =__bss_start            // zero .bss (16-byte aligned bounds)
    ldr     x1, =__bss_end
1:  cmp     x0, x1
    b.hs    2f
    stp     xzr, xzr, [x0], #16
    b       1b

2:  ldr     x0, =__stack_bottom         // paint the stack (see stack_used)
    ldr     x1, =__stack_top
    ldr     x2, ={paint}
3:  cmp     x0, x1
    b.hs    4f
    stp     x2, x2, [x0], #16
    b       3b

4:  bl      fw_main
.Lpark:
    wfe
    b       .Lpark

    // Exception vectors: every entry reports itself and stops (fw_exception).
    .section .text.vectors, "ax"
    .balign 2048
    .global __vectors
__vectors:
    .irp    vec, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15
    .balign 128
    mov     x0, #\vec
    b       .Lexception
    .endr
.Lexception:
    ldr     x1, =__stack_top
    mov     sp, x1
    bl      fw_exception
    b       .Lpark
"#,
        paint = const PAINT,
    );

    /// Stack paint pattern ("STAKSTAK").
    const PAINT: u64 = 0x5354_414b_5354_414b;
    /// Stack peak (bytes from the top) of boot and model load.
    static LOAD_STACK: AtomicUsize = AtomicUsize::new(0);

    extern "C" {
        static __stack_bottom: u64;
        static __stack_top: u64;
    }

    /// The stack region `[bottom, top)` (16-byte aligned, from link.x).
    fn stack_region() -> (usize, usize) {
        // The linker script defines both symbols; only their addresses are taken.
        (core::ptr::addr_of!(__stack_bottom) as usize, core::ptr::addr_of!(__stack_top) as usize)
    }

    /// Bytes of the stack written since it was last painted, and its size.
    fn stack_used() -> (usize, usize) {
        let (lo, hi) = stack_region();
        let mut p = lo;
        // SAFETY: [lo, hi) is RAM reserved for the stack by link.x, 8-byte
        // aligned; the scan reads painted (dead) words and stops at the first
        // word ever written, and reading it has no side effects.
        while p < hi && unsafe { core::ptr::read_volatile(p as *const u64) } == PAINT {
            p += 8;
        }
        (hi - p, hi - lo)
    }

    /// Paints the free part of the stack again (below the live stack
    /// pointer, with a 1 KiB margin), so that [`stack_used`] measures from here.
    #[inline(never)]
    fn repaint_stack() {
        let sp: usize;
        // SAFETY: reading sp has no side effects.
        unsafe { core::arch::asm!("mov {}, sp", out(reg) sp, options(nomem, nostack)) };
        let (lo, _) = stack_region();
        let mut p = lo;
        while p + 1024 < sp {
            // SAFETY: [lo, sp - 1 KiB) lies in the stack region below every
            // live frame; nothing else (no interrupts, one core) uses it.
            unsafe { core::ptr::write_volatile(p as *mut u64, PAINT) };
            p += 8;
        }
    }

    // ------------------------------------------------------------ semihosting

    mod semihosting {
        const SYS_WRITE0: usize = 0x04;
        const SYS_EXIT: usize = 0x18;
        const ADP_STOPPED_APPLICATION_EXIT: u64 = 0x2_0026;

        /// One semihosting call: operation in w0, parameter in x1, result in x0.
        ///
        /// # Safety
        /// `arg` must be what operation `op` expects (a valid pointer to its
        /// parameter block or string), and a debugger or QEMU `-semihosting`
        /// must be there to take the `hlt #0xf000` (without one it traps).
        unsafe fn call(op: usize, arg: usize) -> usize {
            let mut r = op;
            // SAFETY: the caller guarantees `arg`; the call reads memory
            // through it (no `nomem`), writes only x0 and takes no stack.
            unsafe { core::arch::asm!("hlt #0xf000", inout("x0") r, in("x1") arg, options(nostack)) };
            r
        }

        /// SYS_WRITE0: prints the NUL-terminated bytes of `s`.
        pub fn write0(s: &[u8]) {
            if s.last() != Some(&0) {
                return;
            }
            // SAFETY: `s` ends with a NUL, so the host reads inside it.
            unsafe { call(SYS_WRITE0, s.as_ptr() as usize) };
        }

        /// SYS_EXIT, 64-bit form: x1 points to `{reason, exit code}`.
        pub fn exit(code: u32) -> ! {
            let block: [u64; 2] = [ADP_STOPPED_APPLICATION_EXIT, code as u64];
            // SAFETY: `block` is the two-word parameter block SYS_EXIT
            // takes on AArch64 and lives across the call.
            unsafe { call(SYS_EXIT, block.as_ptr() as usize) };
            loop {
                // SAFETY: `wfe` only waits; reached if no host stops us.
                unsafe { core::arch::asm!("wfe", options(nomem, nostack)) };
            }
        }
    }

    /// Line-buffered text output over SYS_WRITE0.
    struct Console {
        buf: [u8; 256],
        len: usize,
    }

    impl Console {
        const fn new() -> Self {
            Console { buf: [0; 256], len: 0 }
        }

        fn flush(&mut self) {
            if self.len > 0 {
                self.buf[self.len] = 0;
                semihosting::write0(&self.buf[..=self.len]);
                self.len = 0;
            }
        }
    }

    impl Write for Console {
        fn write_str(&mut self, s: &str) -> fmt::Result {
            for &b in s.as_bytes() {
                // A NUL would end SYS_WRITE0's string early.
                self.buf[self.len] = if b == 0 { b'?' } else { b };
                self.len += 1;
                if b == b'\n' || self.len == self.buf.len() - 1 {
                    self.flush();
                }
            }
            Ok(())
        }
    }

    #[panic_handler]
    fn panic(info: &PanicInfo) -> ! {
        let mut out = Console::new();
        let _ = writeln!(out, "panic: {info}");
        out.flush();
        semihosting::exit(101)
    }

    /// Called by the exception vectors: reports and exits with code 3.
    #[no_mangle]
    extern "C" fn fw_exception(vector: u64) -> ! {
        let (esr, elr, far): (u64, u64, u64);
        // SAFETY: reading EL1 system registers has no side effects.
        unsafe {
            core::arch::asm!("mrs {}, esr_el1", out(reg) esr, options(nomem, nostack));
            core::arch::asm!("mrs {}, elr_el1", out(reg) elr, options(nomem, nostack));
            core::arch::asm!("mrs {}, far_el1", out(reg) far, options(nomem, nostack));
        }
        let mut out = Console::new();
        let _ = writeln!(
            out,
            "CPU exception: vector {vector} (0-3 current EL SP0, 4-7 SPx: sync/irq/fiq/serror), \
             ESR_EL1 {esr:#x} (class {:#x}), ELR_EL1 {elr:#x}, FAR_EL1 {far:#x}",
            esr >> 26
        );
        out.flush();
        semihosting::exit(3)
    }

    // ------------------------------------------------------------ assets, arena, clock

    /// 64-byte alignment for embedded bytes (`Blob::parse` needs it; the
    /// cubes need 4).
    #[repr(C, align(64))]
    struct Aligned<T: ?Sized>(T);

    /// The blob under assets/ chosen at build time (`SEMRADIFF_BM_MODEL`, see build.rs).
    const MODEL_FILE: &str = env!("SEMRADIFF_BM_MODEL_FILE");
    static BLOB: &Aligned<[u8]> =
        &Aligned(*include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/assets/", env!("SEMRADIFF_BM_MODEL_FILE"))));
    static CUBES: &Aligned<[u8]> =
        &Aligned(*include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/assets/cubes.f32le")));
    static POSES: &Aligned<[u8]> =
        &Aligned(*include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/assets/poses.f64le")));

    const _: () = assert!(plan::ARENA_BYTES > 0);
    /// Bytes of one embedded cube.
    const CUBE_BYTES: usize = plan::CUBE_DIMS[0] * plan::CUBE_DIMS[1] * plan::CUBE_DIMS[2] * 4;

    /// The arena (in `.bss`, zeroed at boot). Only [`fw_main`] touches it, once.
    static mut ARENA: AlignedBuffer<{ plan::ARENA_BYTES }> = AlignedBuffer::new();

    /// The generic timer's virtual count.
    fn ticks() -> u64 {
        let t: u64;
        // SAFETY: CNTVCT_EL0 is readable at EL1 (and at EL0 when enabled); no side effects.
        unsafe { core::arch::asm!("isb", "mrs {}, cntvct_el0", out(reg) t, options(nomem, nostack)) };
        t
    }

    fn ticks_per_s() -> u64 {
        let f: u64;
        // SAFETY: reading CNTFRQ_EL0 has no side effects.
        unsafe { core::arch::asm!("mrs {}, cntfrq_el0", out(reg) f, options(nomem, nostack)) };
        f
    }

    // ------------------------------------------------------------ main

    /// Entered once from `_start`, on core 0, at EL1, with FP/SIMD enabled.
    #[no_mangle]
    extern "C" fn fw_main() -> ! {
        let mut out = Console::new();
        let code = match main(&mut out) {
            Ok(()) => 0,
            Err(e) => {
                let _ = writeln!(out, "error: {e}");
                1
            }
        };
        let (infer, size) = stack_used();
        let load = LOAD_STACK.load(Ordering::Relaxed);
        let used = load.max(infer);
        let _ = writeln!(out, "stack peak {used} of {size} bytes (load {load}, frames + inference {infer})");
        // The paint reached the bottom: the stack has (probably) run into
        // the end of .bss. Nothing guards it (no MMU), so fail loudly.
        let code = if used + 256 > size {
            let _ = writeln!(out, "error: stack overflow (STACK_SIZE in link.x is {size} bytes): raise it");
            code.max(1)
        } else {
            code
        };
        let _ = writeln!(out, "exit {code}");
        out.flush();
        semihosting::exit(code)
    }

    fn main(out: &mut Console) -> Result<(), FwError> {
        if cfg!(feature = "generic-kernels") {
            semradiff_runtime::kernels::force_generic(true);
        }
        let _ = writeln!(
            out,
            "semradiff bare-metal aarch64: preset {}, {} ({} bytes), {} frames of {}x{}x{}, static arena {} bytes",
            semradiff_baremetal_aarch64::PRESET,
            MODEL_FILE,
            BLOB.0.len(),
            CUBES.0.len() / CUBE_BYTES,
            plan::CUBE_DIMS[0],
            plan::CUBE_DIMS[1],
            plan::CUBE_DIMS[2],
            plan::ARENA_BYTES
        );
        // The planner has the last word: a static buffer sized by another
        // configuration or runtime version is refused here.
        let need = arena_bytes(blob_precision(&BLOB.0)?)?;
        if plan::ARENA_BYTES < need {
            return Err(FwError::ArenaTooSmall { have: plan::ARENA_BYTES, need });
        }
        // SAFETY: single core, no interrupts enabled, and this is the only
        // place that takes a reference to ARENA, once (fw_main never returns).
        let arena: &mut [u8] = unsafe { &mut (*core::ptr::addr_of_mut!(ARENA)).0 };
        let assets = Assets { blob: &BLOB.0, cubes: &CUBES.0, poses: &POSES.0 };
        // Stack peak of boot + model load, then the stack is painted again
        // so that the end of fw_main sees the peak of frames + inference.
        let mut after_load = || {
            LOAD_STACK.store(stack_used().0, Ordering::Relaxed);
            repaint_stack();
        };
        let clock = Clock { now: ticks, ticks_per_s: ticks_per_s() };
        let report = run(&assets, arena, Some(clock), Some(&mut after_load))?;
        let _ = report.write(out);
        Ok(())
    }
}
