//! The chapter's published numbers (Tables 8.2-8.4), the figures to beat.

use crate::metrics::ErrorStats;

/// The paper's row for one scenario: its noise column and its method column.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PaperRow {
    /// Noise column (e = y − x).
    pub noise: ErrorStats,
    /// Method column (the paper's PF + FL/LQR estimation error).
    pub method: ErrorStats,
}

/// Tables 8.2 (std), 8.3 (SNR) and 8.4 (absolute error) for scenario `n` (1 or 2).
pub fn paper_row(n: u8) -> Option<PaperRow> {
    let noise = |snr: [f64; 3]| ErrorStats {
        std_rad: [0.173971, 0.181029, 0.168277],
        snr_db: snr,
        max_abs_rad: [0.6141, 0.5173, 0.6012],
        // Not reported by the paper.
        rms_rad: [f64::NAN; 3],
    };
    match n {
        1 => Some(PaperRow {
            noise: noise([9.6586, 12.5690, 15.5428]),
            method: ErrorStats {
                std_rad: [0.046902, 0.055575, 0.049403],
                snr_db: [20.6373, 22.6393, 25.5759],
                max_abs_rad: [0.1573, 0.1710, 0.1452],
                rms_rad: [f64::NAN; 3],
            },
        }),
        2 => Some(PaperRow {
            noise: noise([1.3092, 0.3413, 0.4372]),
            method: ErrorStats {
                std_rad: [0.054185, 0.054281, 0.054268],
                snr_db: [5.7035, 1.1488, 3.3781],
                max_abs_rad: [0.3421, 0.2534, 0.2428],
                rms_rad: [f64::NAN; 3],
            },
        }),
        _ => None,
    }
}
