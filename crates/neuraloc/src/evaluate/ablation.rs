//! The paper's ablation (c), "+ alignment loss": its baseline is a second neural map of the same
//! data trained without the similarity-alignment loss L_kl (`neuraloc map --no-kl`), localized
//! with the full method. `evaluate --ablation-map-no-kl PATH` adds it as the row
//! [`NO_KL_ROW`]; the row of the map trained with L_kl is the method itself (`neural/full`).
//! The map's own header says how it was trained, so a map given in the wrong role is refused.

use crate::map::{MapHeader, MapKind};
use std::path::Path;

/// The table row of the map trained without L_kl (full pipeline).
pub const NO_KL_ROW: &str = "neural/full_without_alignment_loss";

/// The weight of L_kl a neural map was trained with, when its header records its training.
pub fn kl_weight(header: &MapHeader) -> Option<f64> {
    header.hyper.kl_weight().map(f64::from)
}

/// Checks that `header` is a neural map trained without L_kl.
pub fn check_no_kl_map(header: &MapHeader, path: &Path) -> Result<(), String> {
    if header.kind != MapKind::Neural {
        return Err(format!(
            "{}: the ablation map must be a neural map, this is {:?}",
            path.display(),
            header.kind
        ));
    }
    match kl_weight(header) {
        Some(0.0) => Ok(()),
        Some(w) => Err(format!(
            "{}: this map was trained with the alignment loss (weight {w}); build the \
             ablation map with `neuraloc map --no-kl`",
            path.display()
        )),
        None => Err(format!(
            "{}: the map does not record its loss weights (hyper.train.loss.kl)",
            path.display()
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::tests::features;
    use crate::map::SceneBounds;

    fn header(kind: MapKind, hyper: serde_json::Value) -> MapHeader {
        let b = SceneBounds::new([0.0; 3], [1.0; 3]).unwrap();
        MapHeader::new(kind, features(), b, serde_json::from_value(hyper).unwrap())
    }

    #[test]
    fn only_a_neural_map_without_kl_passes() {
        let p = Path::new("a.nlmap");
        let no_kl = header(
            MapKind::Neural,
            serde_json::json!({"train": {"loss": {"kl": 0.0}}}),
        );
        assert_eq!(kl_weight(&no_kl), Some(0.0));
        assert!(check_no_kl_map(&no_kl, p).is_ok());
        let with = header(
            MapKind::Neural,
            serde_json::json!({"train": {"loss": {"kl": 0.01}}}),
        );
        assert!(check_no_kl_map(&with, p).unwrap_err().contains("--no-kl"));
        let explicit = header(MapKind::Explicit, serde_json::json!({}));
        assert!(check_no_kl_map(&explicit, p)
            .unwrap_err()
            .contains("a.nlmap"));
        let unknown = header(MapKind::Neural, serde_json::json!({}));
        assert!(check_no_kl_map(&unknown, p).is_err());
    }
}
