//! Tests of the conversion pipeline and of parallel embedding.

use super::*;
use crate::io::inputs;
use crate::quantize::feature_ranges;
use crate::{embed_all, AlignedBytes, EmbedOptions};

/// The small golden point branch (64 points) and its import options.
fn small_point_branch() -> (checkpoint::StateDict, ImportOptions) {
    let golden = Path::new(env!("CARGO_MANIFEST_DIR")).join("../host-tests/golden");
    let sd = load_model_checkpoint(&golden.join("point_plain.ckpt")).unwrap();
    let opts = ImportOptions {
        input_size: (16, 32),
        points: 64,
        no_attention: false,
        max_memory: import::DEFAULT_MAX_MEMORY,
        normalisation: inputs::REFERENCE_NORMALISATION,
    };
    (sd, opts)
}

/// `n` patterned point inputs of 64 points for [`small_point_branch`].
fn patterned_points(n: usize) -> Vec<Vec<f32>> {
    (0..n)
        .map(|k| {
            (0..64 * 3)
                .map(|i| ((i * 7 + k * 13) % 17) as f32 * 0.1)
                .collect()
        })
        .collect()
}

/// An int8 conversion runs the float network once per calibration input:
/// the activation ranges, channel means and NetVLAD feature ranges come
/// from one pass (there were two).
#[test]
fn int8_conversion_calibrates_in_one_pass() {
    let (sd, opts) = small_point_branch();
    let inputs = patterned_points(5);
    let net = import::import(&sd, &opts).unwrap();
    assert!(
        !feature_ranges::unseen(&net).is_empty(),
        "the point branch has NetVLAD features to calibrate"
    );
    calibrate::FLOAT_RUNS.with(|n| n.set(0));
    let (blob, _, _) = convert_state_dict(&sd, &ConvertOptions::int8(opts, &inputs)).unwrap();
    assert_eq!(calibrate::FLOAT_RUNS.with(|n| n.get()), inputs.len());
    let measured = calibrate::calibrate(&net, &inputs).unwrap();
    assert!(measured
        .features
        .values()
        .flatten()
        .all(|(lo, hi)| lo.is_finite() && lo <= hi));
    assert!(panoloc::Model::from_blob(AlignedBytes::new(&blob).bytes()).is_ok());
}

/// [`embed_all`] shares the inputs out over threads: each descriptor is
/// the one its input gets alone, in the inputs' order.
#[test]
fn embedding_in_parallel_keeps_each_descriptor() {
    let (sd, opts) = small_point_branch();
    let blob = AlignedBytes::new(
        &convert_state_dict(&sd, &ConvertOptions::float(opts, Precision::F32))
            .unwrap()
            .0,
    );
    let inputs = patterned_points(7);
    let all = embed_all(&blob, &inputs, &EmbedOptions::default()).unwrap();
    let alone: Vec<f32> = inputs
        .iter()
        .flat_map(|input| {
            embed_all(&blob, std::slice::from_ref(input), &EmbedOptions::default()).unwrap()
        })
        .collect();
    assert_eq!(all, alone);
    assert!(embed_all(&blob, &[], &EmbedOptions::default())
        .unwrap()
        .is_empty());
}
