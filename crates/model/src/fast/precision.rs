//! The arithmetic precision of the CPU backbone and the choice of engine.

use super::amx;
use std::sync::atomic::{AtomicBool, Ordering};

/// Set (to anything but `0` or empty) to make [`Precision::resolve`] refuse
/// bf16 as if the CPU had no AMX (tests, and an operator's escape hatch).
pub const NO_AMX_ENV: &str = "FUSIONLOC_NO_AMX";

/// Arithmetic of the image backbone's convolutions on the CPU.
///
/// `Bf16` rounds weights and activations to bfloat16 and sums in fp32 on
/// the AMX tile unit (x86-64 Linux with AMX-BF16 only); everything else in
/// the model (heads, attention, scan branch, pooling, residuals between
/// convs) stays fp32.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    Fp32,
    Bf16,
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Fp32 => "fp32",
            Self::Bf16 => "bf16",
        })
    }
}

/// An unknown precision name.
#[derive(Debug, Clone, thiserror::Error)]
#[error("unknown precision `{0}` (expected fp32 or bf16)")]
pub struct ParsePrecisionError(String);

impl std::str::FromStr for Precision {
    type Err = ParsePrecisionError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "fp32" | "f32" => Ok(Self::Fp32),
            "bf16" => Ok(Self::Bf16),
            _ => Err(ParsePrecisionError(s.to_string())),
        }
    }
}

/// Why bf16 cannot be used here.
pub fn bf16_unavailable() -> Option<String> {
    if std::env::var(NO_AMX_ENV).is_ok_and(|v| !v.is_empty() && v != "0") {
        return Some(format!("{NO_AMX_ENV} is set"));
    }
    amx::hw_support().err().map(|e| e.to_string())
}

impl Precision {
    /// What this machine runs when `self` is asked for: bf16 needs AMX-BF16
    /// and the kernel's permission for the tile state (and no
    /// [`NO_AMX_ENV`]); otherwise fp32, with one warning per process.
    pub fn resolve(self) -> Precision {
        match self {
            Self::Fp32 => Self::Fp32,
            Self::Bf16 => match bf16_unavailable() {
                None => Self::Bf16,
                Some(why) => {
                    static WARNED: AtomicBool = AtomicBool::new(false);
                    if !WARNED.swap(true, Ordering::Relaxed) {
                        tracing::warn!("bf16 requested but not available ({why}): using fp32");
                    }
                    Self::Fp32
                }
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn precision_parses_and_prints() {
        assert_eq!("bf16".parse::<Precision>().unwrap(), Precision::Bf16);
        assert_eq!("FP32".parse::<Precision>().unwrap(), Precision::Fp32);
        assert!("fp16".parse::<Precision>().is_err());
        assert_eq!(Precision::Bf16.to_string(), "bf16");
        assert_eq!(Precision::default(), Precision::Fp32);
    }

    /// Run by [`forcing_no_amx_falls_back_to_fp32`] in a child process with
    /// the environment variable set (so the other tests of this process
    /// never see it); prints what `resolve` chose.
    #[test]
    #[ignore = "run as a child process by forcing_no_amx_falls_back_to_fp32"]
    fn child_reports_resolved_precision() {
        println!("RESOLVED={}", Precision::Bf16.resolve());
    }

    /// Issue 17: with `FUSIONLOC_NO_AMX` set, asking for bf16 gives fp32
    /// (as on a CPU without AMX); without it, bf16 exactly when the hardware
    /// check passes.
    #[test]
    fn forcing_no_amx_falls_back_to_fp32() {
        let exe = std::env::current_exe().unwrap();
        let run = |force: bool| {
            let mut cmd = std::process::Command::new(&exe);
            cmd.args([
                "--exact",
                "fast::precision::tests::child_reports_resolved_precision",
                "--ignored",
                "--nocapture",
                "--test-threads",
                "1",
            ]);
            if force {
                cmd.env(NO_AMX_ENV, "1");
            } else {
                cmd.env_remove(NO_AMX_ENV);
            }
            let out = cmd.output().unwrap();
            let text = String::from_utf8_lossy(&out.stdout).to_string();
            assert!(out.status.success(), "{text}");
            // (the harness prints `test <name> ... ` on the same line)
            text.lines()
                .find_map(|l| l.split_once("RESOLVED=").map(|(_, v)| v.trim().to_string()))
                .unwrap_or_else(|| panic!("child printed no result: {text}"))
        };
        assert_eq!(run(true), "fp32");
        let want = if amx::available() { "bf16" } else { "fp32" };
        assert_eq!(run(false), want);
    }
}
