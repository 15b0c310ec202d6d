//! Per-axis MSE, RMSE, MAE and R2 (raw units), and the paper's table layout
//! (Tables II and III: model or condition, task, the four figures).

use std::fmt::Write as _;

use serde::Serialize;

use crate::rig::Axis;

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct AxisMetrics {
    pub mse: f64,
    pub rmse: f64,
    pub mae: f64,
    pub r2: f64,
}

/// Translation, rotation, knob.
pub type Metrics = [AxisMetrics; 3];

/// Metrics of predictions against truths, per axis. R2 = 1 - SS_res / SS_tot
/// (as scikit-learn's `r2_score`; a constant truth gives 0 when the fit is
/// not exact, 1 when it is).
pub fn metrics(pred: &[[f32; 3]], truth: &[[f32; 3]]) -> Metrics {
    std::array::from_fn(|a| {
        let n = pred.len().min(truth.len());
        if n == 0 {
            return AxisMetrics::default();
        }
        let mean = truth[..n].iter().map(|t| t[a] as f64).sum::<f64>() / n as f64;
        let (mut se, mut ae, mut tot) = (0.0, 0.0, 0.0);
        for i in 0..n {
            let e = pred[i][a] as f64 - truth[i][a] as f64;
            se += e * e;
            ae += e.abs();
            let dt = truth[i][a] as f64 - mean;
            tot += dt * dt;
        }
        let mse = se / n as f64;
        let r2 = if tot > 0.0 {
            1.0 - se / tot
        } else if se == 0.0 {
            1.0
        } else {
            0.0
        };
        AxisMetrics { mse, rmse: mse.sqrt(), mae: ae / n as f64, r2 }
    })
}

/// One row group of a table: a model (or condition) and its metrics.
#[derive(Clone, Debug, Serialize)]
pub struct Row {
    pub label: String,
    pub metrics: Metrics,
}

fn task(i: usize) -> &'static str {
    match Axis::ALL[i] {
        Axis::Translation => "Translation",
        Axis::Rotation => "Rotation",
        Axis::Knob => "Knob",
    }
}

/// The paper's layout in markdown: `| Model | Task | MSE | RMSE | MAE | R2 |`.
pub fn markdown(title: &str, first: &str, rows: &[Row]) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "**{title}**\n");
    let _ = writeln!(s, "| {first} | Task | MSE | RMSE | MAE | R² |");
    let _ = writeln!(s, "|---|---|---:|---:|---:|---:|");
    for r in rows {
        for (i, m) in r.metrics.iter().enumerate() {
            let label = if i == 0 { r.label.as_str() } else { "" };
            let _ = writeln!(s, "| {label} | {} | {:.4} | {:.4} | {:.4} | {:.3} |", task(i), m.mse, m.rmse, m.mae, m.r2);
        }
    }
    s
}

/// The same rows as CSV (`table,model,task,mse,rmse,mae,r2`), full precision.
pub fn csv(table: &str, rows: &[Row]) -> String {
    let mut s = String::new();
    for r in rows {
        for (i, m) in r.metrics.iter().enumerate() {
            let _ = writeln!(s, "{table},{},{},{},{},{},{}", r.label.replace(',', ";"), task(i).to_lowercase(), m.mse, m.rmse, m.mae, m.r2);
        }
    }
    s
}

pub const CSV_HEADER: &str = "table,model,task,mse,rmse,mae,r2\n";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metrics_on_known_numbers() {
        // truth 1,2,3,4 ; pred 1,2,3,5: se = 1, ae = 1, mean 2.5, ss_tot = 5
        let truth: Vec<[f32; 3]> = [1.0, 2.0, 3.0, 4.0].iter().map(|&v| [v, v, 0.5]).collect();
        let pred: Vec<[f32; 3]> = [1.0, 2.0, 3.0, 5.0].iter().map(|&v| [v, 2.5, 0.5]).collect();
        let m = metrics(&pred, &truth);
        assert!((m[0].mse - 0.25).abs() < 1e-12);
        assert!((m[0].rmse - 0.5).abs() < 1e-12);
        assert!((m[0].mae - 0.25).abs() < 1e-12);
        assert!((m[0].r2 - 0.8).abs() < 1e-12);
        // Predicting the mean scores R2 = 0; MSE = variance = 1.25.
        assert!(m[1].r2.abs() < 1e-12 && (m[1].mse - 1.25).abs() < 1e-12);
        // A constant truth met exactly.
        assert_eq!(m[2].r2, 1.0);
        assert_eq!(m[2].mse, 0.0);
    }

    #[test]
    fn table_has_the_papers_layout() {
        let rows = vec![Row { label: "DINO-CVA".into(), metrics: [AxisMetrics { mse: 0.01, rmse: 0.1, mae: 0.05, r2: 0.97 }; 3] }];
        let md = markdown("Episode-based", "Model", &rows);
        assert!(md.contains("| Model | Task | MSE | RMSE | MAE | R² |"));
        assert!(md.contains("| DINO-CVA | Translation | 0.0100 | 0.1000 | 0.0500 | 0.970 |"));
        assert!(md.contains("|  | Knob |"));
        let c = csv("episode", &rows);
        assert_eq!(c.lines().count(), 3);
        assert!(c.starts_with("episode,DINO-CVA,translation,0.01,"));
    }
}
