//! The kernel variant (instruction set) the kernels run, chosen at run time.
//!
//! An [`Isa`] value names one set of code paths. [`Isa::detect`] reads the
//! CPU's features once (CPUID and XGETBV through `core::arch`, no `std`), a
//! [`crate::Model`] stores the result and the graph passes it to every kernel
//! call; a caller may force any variant the CPU supports
//! ([`crate::Model::with_isa`]), e.g. the portable one for reproducible
//! calibration. Each x86-64 variant's hot loops are functions compiled with
//! `#[target_feature(enable = ...)]` for exactly the features below, and are
//! only called once detection (or [`Isa::is_supported`]) has proved them:
//!
//! | variant | features enabled |
//! | --- | --- |
//! | [`Isa::Portable`] | none (portable Rust) |
//! | [`Isa::Sse2`] | SSE2 intrinsics (every x86-64) |
//! | [`Isa::Avx2Fma`] | `avx,avx2,fma` |
//! | [`Isa::Avx512`] | `avx,avx2,fma,avx512f,avx512bw,avx512dq,avx512vl` |
//! | [`Isa::Avx512Vnni`] | the above and `avx512vnni` |
//!
//! On AArch64 NEON is part of the base architecture: [`Isa::Neon`] is
//! always supported there. [`Isa::NeonDot`] (the dot-product extension's
//! `sdot`) is supported only in builds for CPUs that have it
//! (`-C target-feature=+dotprod`, or a `-C target-cpu` that implies it):
//! reading the ID registers from user mode is emulated by Linux 4.11 and
//! later only, and `core` has no `std` to ask the OS (`getauxval`), so it is
//! not detected at run time and never claimed without the build's promise.
//!
//! On other architectures (Cortex-M) there is nothing to detect: only
//! [`Isa::Portable`] exists, and it means the kernels the build selects at
//! compile time (e.g. the Cortex-M DSP ones where `target_feature = "dsp"`).

/// A kernel variant. Ordered, within each architecture's variants, from the
/// most portable to the fastest ([`Isa::Portable`] first, x86-64 ones, then
/// AArch64 ones); every kernel family maps each variant to the best code
/// path it has for it (a family without AVX-512 code runs its AVX2 path
/// under [`Isa::Avx512`], one without NEON code its portable path under
/// [`Isa::Neon`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Isa {
    /// Portable Rust only: the scalar-loop kernels (the Cortex-M ones),
    /// autovectorised by LLVM for the build's baseline, without FMA.
    Portable,
    /// x86-64 SSE2 intrinsics (`pmaddwd` int8 kernels): every x86-64 CPU.
    Sse2,
    /// x86-64 AVX2 and FMA (Haswell, Zen and later).
    Avx2Fma,
    /// x86-64 AVX-512 F, BW, DQ and VL (with AVX2 and FMA).
    Avx512,
    /// [`Isa::Avx512`] with AVX-512 VNNI (`vpdpbusd` int8 dot products).
    Avx512Vnni,
    /// AArch64 NEON (Advanced SIMD) intrinsics: every AArch64 CPU.
    Neon,
    /// [`Isa::Neon`] with the dot-product extension (`sdot` int8 dot
    /// products); supported only by builds compiled with
    /// `target_feature = "dotprod"` (see the module documentation).
    NeonDot,
}

impl Isa {
    /// Every variant, most portable first.
    pub const ALL: [Isa; 7] = [
        Isa::Portable,
        Isa::Sse2,
        Isa::Avx2Fma,
        Isa::Avx512,
        Isa::Avx512Vnni,
        Isa::Neon,
        Isa::NeonDot,
    ];

    /// A short lower-case name (`"portable"`, `"sse2"`, `"avx2-fma"`,
    /// `"avx512"`, `"avx512-vnni"`, `"neon"`, `"neon-dot"`), for logs and
    /// benchmarks.
    pub const fn name(self) -> &'static str {
        match self {
            Isa::Portable => "portable",
            Isa::Sse2 => "sse2",
            Isa::Avx2Fma => "avx2-fma",
            Isa::Avx512 => "avx512",
            Isa::Avx512Vnni => "avx512-vnni",
            Isa::Neon => "neon",
            Isa::NeonDot => "neon-dot",
        }
    }

    /// The variant named `name` (as [`Isa::name`] writes it), if any.
    pub fn from_name(name: &str) -> Option<Isa> {
        Isa::ALL.into_iter().find(|i| i.name() == name)
    }

    /// The fastest variant this CPU supports (queries the CPU: call it once
    /// and keep the value).
    pub fn detect() -> Isa {
        let f = cpu::features();
        Isa::ALL
            .into_iter()
            .rev()
            .find(|i| i.supported_by(f))
            .unwrap_or(Isa::Portable)
    }

    /// Whether this CPU (and its operating system, for the AVX register
    /// state) can run the variant's code.
    pub fn is_supported(self) -> bool {
        self.supported_by(cpu::features())
    }

    /// The variants this CPU supports, most portable first.
    pub fn supported() -> impl Iterator<Item = Isa> {
        let f = cpu::features();
        Isa::ALL.into_iter().filter(move |i| i.supported_by(f))
    }

    /// Whether the variant's float kernels use fused multiply-adds (unless
    /// made [reproducible](Kernels::reproducible)): the AVX2 + FMA ones.
    const fn has_fma_kernels(self) -> bool {
        matches!(self, Isa::Avx2Fma | Isa::Avx512 | Isa::Avx512Vnni)
    }

    fn supported_by(self, f: cpu::Features) -> bool {
        match self {
            Isa::Portable => true,
            Isa::Sse2 => f.sse2,
            Isa::Avx2Fma => f.avx2_fma,
            Isa::Avx512 => f.avx512,
            Isa::Avx512Vnni => f.avx512 && f.vnni,
            Isa::Neon => f.neon,
            Isa::NeonDot => f.neon && f.dotprod,
        }
    }
}

/// A kernel variant proven to run on this CPU: the value the kernel
/// functions take (and a [`crate::Model`] stores). It can only be made by
/// detection or by checking a requested [`Isa`], so the safe kernel API
/// never runs an instruction the CPU lacks.
///
/// It also says whether the float kernels may use fused multiply-adds (the
/// default where the variant has FMA) or must be
/// [reproducible](Kernels::reproducible): separate multiply and add, in the
/// reference's order, so that their results are bit-identical to the
/// portable variant's (and to every other reproducible variant's) while
/// still running the variant's wider vectors.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Kernels {
    isa: Isa,
    fused: bool,
}

impl Kernels {
    /// The portable variant, which runs everywhere.
    pub const PORTABLE: Kernels = Kernels {
        isa: Isa::Portable,
        fused: false,
    };

    /// The fastest variant of this CPU ([`Isa::detect`]).
    pub fn detect() -> Kernels {
        Kernels::checked(Isa::detect())
    }

    /// `isa` if this CPU supports it, else `None`.
    pub fn new(isa: Isa) -> Option<Kernels> {
        isa.is_supported().then(|| Kernels::checked(isa))
    }

    /// `isa`, known to be supported.
    fn checked(isa: Isa) -> Kernels {
        Kernels {
            isa,
            fused: isa.has_fma_kernels(),
        }
    }

    /// Every variant this CPU supports, most portable first.
    pub fn supported() -> impl Iterator<Item = Kernels> {
        Isa::supported().map(Kernels::checked)
    }

    /// The variant.
    pub const fn isa(self) -> Isa {
        self.isa
    }

    /// The same variant with reproducible float kernels: no fused
    /// multiply-add, every sum in the scalar reference's order, so `f32`
    /// results are bit-identical in every variant (and on every target with
    /// IEEE single precision). Integer kernels are bit-exact in every
    /// variant anyway. How int8 blobs run their float ops and how
    /// calibration runs the float network.
    pub const fn reproducible(self) -> Kernels {
        Kernels {
            isa: self.isa,
            fused: false,
        }
    }

    /// Whether the float kernels may use fused multiply-adds.
    pub const fn fused(self) -> bool {
        self.fused
    }
}

#[cfg(target_arch = "x86_64")]
mod cpu {
    use core::arch::x86_64::{__cpuid_count, _xgetbv, CpuidResult};

    /// What the CPU and the OS support, grouped as the variants need it.
    #[derive(Clone, Copy)]
    pub(super) struct Features {
        pub sse2: bool,
        pub avx2_fma: bool,
        pub avx512: bool,
        pub vnni: bool,
        pub neon: bool,
        pub dotprod: bool,
    }

    fn cpuid(leaf: u32, sub: u32) -> CpuidResult {
        // SAFETY: CPUID exists on every x86-64 CPU (the `unsafe` is only
        // needed by toolchains where the intrinsic is still `unsafe`).
        #[allow(unused_unsafe)]
        unsafe {
            __cpuid_count(leaf, sub)
        }
    }

    fn bit(x: u32, b: u32) -> bool {
        x >> b & 1 == 1
    }

    pub(super) fn features() -> Features {
        let max_leaf = cpuid(0, 0).eax;
        let l1 = cpuid(1, 0);
        let l7 = if max_leaf >= 7 {
            cpuid(7, 0)
        } else {
            CpuidResult {
                eax: 0,
                ebx: 0,
                ecx: 0,
                edx: 0,
            }
        };
        // The OS saves the vector registers it enabled in XCR0: XMM and YMM
        // (bits 1, 2) for AVX, plus opmask and ZMM (bits 5, 6, 7) for
        // AVX-512. XGETBV exists when CPUID reports OSXSAVE.
        let xcr0 = if bit(l1.ecx, 27) {
            // SAFETY: OSXSAVE (CPUID.1:ECX bit 27) means the CPU has XGETBV
            // and the OS enabled it, so the `xsave` instruction the
            // intrinsic needs is there.
            unsafe { _xgetbv(0) }
        } else {
            0
        };
        let ymm = xcr0 & 0x6 == 0x6;
        let zmm = ymm && xcr0 & 0xe0 == 0xe0;
        let avx = bit(l1.ecx, 28) && ymm;
        let fma = bit(l1.ecx, 12);
        let avx2 = bit(l7.ebx, 5);
        let avx512 = bit(l7.ebx, 16) // F
            && bit(l7.ebx, 17) // DQ
            && bit(l7.ebx, 30) // BW
            && bit(l7.ebx, 31); // VL
        let avx2_fma = avx && avx2 && fma;
        Features {
            sse2: bit(l1.edx, 26),
            avx2_fma,
            avx512: avx2_fma && avx512 && zmm,
            vnni: bit(l7.ecx, 11),
            neon: false,
            dotprod: false,
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod cpu {
    /// Nothing to detect at run time: NEON is baseline on AArch64, the
    /// dot-product extension is what the build promises (see the module
    /// documentation), and elsewhere only the portable variant exists.
    #[derive(Clone, Copy)]
    pub(super) struct Features {
        pub sse2: bool,
        pub avx2_fma: bool,
        pub avx512: bool,
        pub vnni: bool,
        pub neon: bool,
        pub dotprod: bool,
    }

    pub(super) fn features() -> Features {
        Features {
            sse2: false,
            avx2_fma: false,
            avx512: false,
            vnni: false,
            neon: cfg!(all(target_arch = "aarch64", target_feature = "neon")),
            dotprod: cfg!(all(
                target_arch = "aarch64",
                target_feature = "neon",
                target_feature = "dotprod"
            )),
        }
    }
}

/// Runs `body` with variant `isa` if this CPU supports it, else prints why
/// it is skipped (the test then passes without running: see the output).
#[cfg(test)]
pub(crate) fn test_on(isa: Isa, body: fn(Kernels)) {
    extern crate std;
    match Kernels::new(isa) {
        Some(kernels) => body(kernels),
        None => std::println!("skipped: this CPU does not support {}", isa.name()),
    }
}

/// `per_isa! { fn name(kernels) { body } }`: a module `name` with one test
/// per kernel variant (`portable`, `sse2`, `avx2_fma`, `avx512`,
/// `avx512_vnni`, `neon`, `neon_dot`), each running `body` with that variant, or printing that
/// it is skipped when the CPU lacks it (as tract's per-variant test macros).
#[cfg(test)]
macro_rules! per_isa {
    ($(#[$meta:meta])* fn $name:ident($kernels:ident) $body:block) => {
        $(#[$meta])*
        mod $name {
            #[allow(unused_imports)]
            use super::*;
            use $crate::kernels::isa::{test_on, Isa, Kernels};

            fn body($kernels: Kernels) $body

            #[test]
            fn portable() {
                test_on(Isa::Portable, body);
            }

            #[test]
            fn sse2() {
                test_on(Isa::Sse2, body);
            }

            #[test]
            fn avx2_fma() {
                test_on(Isa::Avx2Fma, body);
            }

            #[test]
            fn avx512() {
                test_on(Isa::Avx512, body);
            }

            #[test]
            fn avx512_vnni() {
                test_on(Isa::Avx512Vnni, body);
            }

            #[test]
            fn neon() {
                test_on(Isa::Neon, body);
            }

            #[test]
            fn neon_dot() {
                test_on(Isa::NeonDot, body);
            }
        }
    };
}
#[cfg(test)]
pub(crate) use per_isa;

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;

    #[test]
    fn portable_is_always_supported_and_detect_is_supported() {
        assert!(Isa::Portable.is_supported());
        let best = Isa::detect();
        assert!(best.is_supported());
        assert_eq!(Isa::supported().last(), Some(best));
        // The AArch64 variants, after the x86-64 ones in the order.
        let aarch64 = |i: Isa| matches!(i, Isa::Neon | Isa::NeonDot);
        for isa in Isa::ALL {
            assert_eq!(Isa::from_name(isa.name()), Some(isa));
            if isa == Isa::Portable || (isa <= best && aarch64(isa) == aarch64(best)) {
                // Each variant's features include the previous ones' (of
                // the same architecture).
                assert!(isa.is_supported(), "{isa:?}");
            }
            if isa.is_supported() && isa != Isa::Portable {
                assert_eq!(aarch64(isa), cfg!(target_arch = "aarch64"), "{isa:?}");
            }
        }
        assert_eq!(
            Isa::Neon.is_supported(),
            cfg!(target_arch = "aarch64"),
            "NEON is baseline on AArch64, absent elsewhere"
        );
        assert_eq!(
            Isa::NeonDot.is_supported(),
            cfg!(all(target_arch = "aarch64", target_feature = "dotprod")),
            "dot product: exactly where the build promises it"
        );
        std::println!("detected: {}", best.name());
        for k in Kernels::supported() {
            assert_eq!(
                k.fused(),
                matches!(k.isa(), Isa::Avx2Fma | Isa::Avx512 | Isa::Avx512Vnni)
            );
            assert!(!k.reproducible().fused());
            assert_eq!(k.reproducible().isa(), k.isa());
        }
        assert!(!Kernels::PORTABLE.fused());
    }

    #[cfg(target_arch = "aarch64")]
    #[test]
    fn aarch64_variants_agree_with_std() {
        // NEON always; the dot product only where the build promises it,
        // and then the CPU (as the OS reports it to `std`) must have it.
        assert_eq!(
            Isa::Neon.is_supported(),
            std::arch::is_aarch64_feature_detected!("neon")
        );
        if Isa::NeonDot.is_supported() {
            assert!(std::arch::is_aarch64_feature_detected!("dotprod"));
        }
        std::println!(
            "the CPU has dotprod: {}; this build uses it: {}",
            std::arch::is_aarch64_feature_detected!("dotprod"),
            Isa::NeonDot.is_supported()
        );
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn detection_agrees_with_std() {
        let std_says = |isa: Isa| match isa {
            Isa::Portable => true,
            Isa::Sse2 => std::is_x86_feature_detected!("sse2"),
            Isa::Avx2Fma => {
                std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
            }
            Isa::Avx512 => {
                std::is_x86_feature_detected!("avx2")
                    && std::is_x86_feature_detected!("fma")
                    && std::is_x86_feature_detected!("avx512f")
                    && std::is_x86_feature_detected!("avx512bw")
                    && std::is_x86_feature_detected!("avx512dq")
                    && std::is_x86_feature_detected!("avx512vl")
            }
            Isa::Avx512Vnni => std_says_vnni(),
            Isa::Neon | Isa::NeonDot => false,
        };
        fn std_says_vnni() -> bool {
            std::is_x86_feature_detected!("avx2")
                && std::is_x86_feature_detected!("fma")
                && std::is_x86_feature_detected!("avx512f")
                && std::is_x86_feature_detected!("avx512bw")
                && std::is_x86_feature_detected!("avx512dq")
                && std::is_x86_feature_detected!("avx512vl")
                && std::is_x86_feature_detected!("avx512vnni")
        }
        for isa in Isa::ALL {
            assert_eq!(isa.is_supported(), std_says(isa), "{isa:?}");
        }
    }
}
