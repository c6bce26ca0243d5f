//! Text to the host's stdout through semihosting, without `core::fmt`
//! (numbers are written digit by digit), so the image links no formatting.

use cortex_m_semihosting::hio::{self, HostStream};

/// The host's stdout.
pub struct Out(HostStream);

/// Semihosting refused to open or write the host's stdout.
#[derive(Clone, Copy, Debug)]
pub struct OutError;

impl Out {
    /// Opens the host's stdout.
    pub fn open() -> Result<Self, OutError> {
        hio::hstdout().map(Out).map_err(|()| OutError)
    }

    /// Writes `s`.
    pub fn str(&mut self, s: &str) -> Result<&mut Self, OutError> {
        self.0.write_all(s.as_bytes()).map_err(|()| OutError)?;
        Ok(self)
    }

    /// Writes `v` in decimal.
    pub fn dec(&mut self, v: u64) -> Result<&mut Self, OutError> {
        let mut digits = [0u8; 20];
        let mut start = digits.len();
        let mut rest = v;
        for d in digits.iter_mut().rev() {
            // `rest % 10 < 10`, so the digit is an ASCII digit.
            *d = b'0' + (rest % 10) as u8;
            rest /= 10;
            start -= 1;
            if rest == 0 {
                break;
            }
        }
        self.bytes(digits.get(start..).unwrap_or(&digits))
    }

    /// Writes `v` as 16 lower-case hex digits.
    pub fn hex(&mut self, v: u64) -> Result<&mut Self, OutError> {
        let mut digits = [0u8; 16];
        for (i, d) in digits.iter_mut().enumerate() {
            let nibble = (v >> (60 - 4 * i)) & 0xF;
            *d = b"0123456789abcdef"
                .get(nibble as usize)
                .copied()
                .unwrap_or(b'?');
        }
        self.bytes(&digits)
    }

    fn bytes(&mut self, b: &[u8]) -> Result<&mut Self, OutError> {
        self.0.write_all(b).map_err(|()| OutError)?;
        Ok(self)
    }
}
