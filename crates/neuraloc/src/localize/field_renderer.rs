//! The trained field as the renderer of a neural map's candidate points.

use super::candidates::{RayRenderer, RenderedRays};
use neuraloc_field::field::{FieldError, NeuralField, RenderOptions};

/// The trained field as a [`RayRenderer`]: depth from the first-surface search (for the
/// visibility test), descriptor and context in the band around each candidate point's own
/// distance, as semantic training renders a keypoint ray around its measured depth (no
/// colour: matching does not use it; pose verification renders descriptors on its own,
/// see [`RayRenderer::descriptors_at`]). Centring the band on the field's surface instead
/// moves it by the field's depth error (about 1 cm median on 7-Scenes) and renders what no
/// training ray saw.
pub struct FieldRenderer {
    pub field: NeuralField,
}

/// The distance to the field's first surface along each ray from `origin` within
/// `near..far` (NaN where the ray meets none): the first-surface search alone, no colour,
/// descriptor or context.
pub fn surface_depths(
    field: &NeuralField,
    origin: [f32; 3],
    dirs: &[[f32; 3]],
    near: f32,
    far: f32,
) -> Result<Vec<f32>, FieldError> {
    let mut opts = RenderOptions::for_field(field, near, far);
    opts.colour = false;
    opts.descriptor = false;
    opts.context = false;
    let r = field.render_rays(&vec![origin; dirs.len()], dirs, &opts)?;
    Ok(r.hit
        .iter()
        .zip(&r.depth)
        .map(|(&h, &d)| if h { d } else { f32::NAN })
        .collect())
}

impl RayRenderer for FieldRenderer {
    fn descriptor_dim(&self) -> usize {
        self.field.config().desc_dim
    }
    fn context_dim(&self) -> usize {
        self.field.config().ctx_dim
    }
    fn render_rays(
        &self,
        origin: [f32; 3],
        dirs: &[[f32; 3]],
        distances: &[f32],
        near: f32,
        far: f32,
    ) -> Result<RenderedRays, String> {
        let fail = |e: FieldError| format!("rendering candidates: {e}");
        let depth = surface_depths(&self.field, origin, dirs, near, far).map_err(fail)?;
        let opts = RenderOptions::for_field(&self.field, near, far);
        let origins = vec![origin; dirs.len()];
        let (desc, ctx) = self
            .field
            .render_semantics_at(
                &origins,
                dirs,
                distances,
                opts.fine_samples,
                opts.fine_half_width,
            )
            .map_err(fail)?;
        Ok(RenderedRays { depth, desc, ctx })
    }

    fn descriptors_at(
        &self,
        origin: [f32; 3],
        dirs: &[[f32; 3]],
        distances: &[f32],
    ) -> Result<Option<Vec<f32>>, String> {
        let opts = RenderOptions::for_field(&self.field, 0.0, 1.0);
        let origins = vec![origin; dirs.len()];
        let (desc, _) = self
            .field
            .render_heads_at(
                &origins,
                dirs,
                distances,
                super::verify::VERIFIED_BAND_SAMPLES,
                opts.fine_half_width,
                [true, false],
            )
            .map_err(|e| format!("rendering descriptors to verify a pose: {e}"))?;
        Ok(Some(desc))
    }
}
