//! The fast kernels against the naive reference on random layers: random sizes (odd and even),
//! strides 1 and 2, dilations 1 and 2, TF "same" and explicit padding, every activation.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::reference::conv2d_naive;
use super::*;

fn random(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.gen_range(-1.0f32..1.0)).collect()
}

fn random_map(rng: &mut ChaCha8Rng, h: usize, w: usize, c: usize) -> Hwc {
    Hwc::from_vec(h, w, c, random(rng, h * w * c)).unwrap()
}

fn max_abs_diff(a: &Hwc, b: &Hwc) -> f32 {
    assert_eq!(a.shape(), b.shape());
    a.data
        .iter()
        .zip(&b.data)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn paddings(rng: &mut ChaCha8Rng) -> [Padding; 2] {
    [
        Padding::Same,
        Padding::Explicit {
            top: rng.gen_range(0..3),
            bottom: rng.gen_range(0..3),
            left: rng.gen_range(0..3),
            right: rng.gen_range(0..3),
        },
    ]
}

const ACTS: [Activation; 3] = [Activation::None, Activation::Relu, Activation::Relu6];

#[test]
fn same_padding_matches_tensorflow() {
    // 513 -> 257 with one pixel each side; an even size puts the odd pixel at the end.
    let g = axis_geometry(513, 3, 2, 1, None).unwrap();
    assert_eq!((g.output, g.pad_before), (257, 1));
    let g = axis_geometry(640, 3, 2, 1, None).unwrap();
    assert_eq!((g.output, g.pad_before), (320, 0));
    let g = axis_geometry(33, 3, 1, 2, None).unwrap();
    assert_eq!((g.output, g.pad_before), (33, 2));
    assert!(axis_geometry(2, 5, 1, 1, Some((0, 0))).is_none());
}

#[test]
fn depthwise_matches_naive() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut cases = 0;
    for &stride in &[1usize, 2] {
        for &dil in &[1usize, 2] {
            for &k in &[3usize, 5] {
                // Channel counts that exercise the 64-lane, 16-lane and scalar paths.
                for &c in &[3usize, 16, 83, 144] {
                    let h = rng.gen_range(5..14);
                    let w = rng.gen_range(5..14);
                    let x = random_map(&mut rng, h, w, c);
                    let wt = random(&mut rng, c * k * k);
                    let b = random(&mut rng, c);
                    for pad in paddings(&mut rng) {
                        let act = ACTS[cases % 3];
                        let layer = DepthwiseConv::new(
                            c,
                            (k, k),
                            &wt,
                            Some(&b),
                            (stride, stride),
                            (dil, dil),
                            pad,
                            act,
                        )
                        .unwrap();
                        let Ok(fast) = layer.forward(&x) else {
                            continue;
                        };
                        let slow = conv2d_naive(
                            &x,
                            &wt,
                            &b,
                            c,
                            (k, k),
                            c,
                            (stride, stride),
                            (dil, dil),
                            pad,
                            act,
                        );
                        let d = max_abs_diff(&fast, &slow);
                        assert!(d < 1e-5, "c={c} k={k} s={stride} d={dil} {pad:?}: {d}");
                        cases += 1;
                    }
                }
            }
        }
    }
    assert!(cases > 50);
}

#[test]
fn pointwise_matches_naive_with_residual() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for (i, &(h, w, cin, cout)) in [
        (1, 1, 3, 5),
        (7, 9, 16, 24),
        (5, 7, 24, 147),
        (13, 6, 96, 33),
        (31, 41, 40, 17),
        // Whole vector blocks (the register-tiled path): 64, 16 + 8-wide tails, many blocks.
        (9, 11, 24, 144),
        (3, 17, 160, 96),
        (6, 7, 32, 8),
        (2, 13, 64, 4),
    ]
    .iter()
    .enumerate()
    {
        let x = random_map(&mut rng, h, w, cin);
        let wt = random(&mut rng, cin * cout);
        let b = random(&mut rng, cout);
        let act = ACTS[i % 3];
        let layer = PointwiseConv::new(cin, cout, &wt, Some(&b), act).unwrap();
        let slow = conv2d_naive(
            &x,
            &wt,
            &b,
            cout,
            (1, 1),
            1,
            (1, 1),
            (1, 1),
            Padding::Same,
            act,
        );
        assert!(max_abs_diff(&layer.forward(&x).unwrap(), &slow) < 1e-4);

        // Residual: act(conv + r) equals the naive linear conv plus r, then act.
        let r = random_map(&mut rng, h, w, cout);
        let lin = conv2d_naive(
            &x,
            &wt,
            &b,
            cout,
            (1, 1),
            1,
            (1, 1),
            (1, 1),
            Padding::Same,
            Activation::None,
        );
        let mut expect = lin.clone();
        for (e, rv) in expect.data.iter_mut().zip(&r.data) {
            *e = act.apply(*e + rv);
        }
        let got = layer.forward_residual(&x, Some(&r)).unwrap();
        assert!(max_abs_diff(&got, &expect) < 1e-4);
    }
}

#[test]
fn dense_matches_naive() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for &stride in &[1usize, 2] {
        for &dil in &[1usize, 2] {
            for &(k, cin, cout) in &[
                (3usize, 3usize, 32usize),
                (3, 3, 21),
                (3, 8, 5),
                (3, 16, 24),
                (3, 5, 64),
                (1, 4, 6),
                (5, 2, 3),
            ] {
                let h = rng.gen_range(6..20);
                let w = rng.gen_range(6..20);
                let x = random_map(&mut rng, h, w, cin);
                let wt = random(&mut rng, cout * cin * k * k);
                let b = random(&mut rng, cout);
                for pad in paddings(&mut rng) {
                    let act = ACTS[(h + w) % 3];
                    let layer = DenseConv::new(
                        cin,
                        cout,
                        (k, k),
                        &wt,
                        Some(&b),
                        (stride, stride),
                        (dil, dil),
                        pad,
                        act,
                    )
                    .unwrap();
                    let Ok(fast) = layer.forward(&x) else {
                        continue;
                    };
                    let slow = conv2d_naive(
                        &x,
                        &wt,
                        &b,
                        cout,
                        (k, k),
                        1,
                        (stride, stride),
                        (dil, dil),
                        pad,
                        act,
                    );
                    let d = max_abs_diff(&fast, &slow);
                    assert!(d < 1e-4, "k={k} s={stride} d={dil} {pad:?}: {d}");
                }
            }
        }
    }
}

#[test]
fn wrong_shapes_are_errors() {
    assert!(matches!(
        DepthwiseConv::new(
            4,
            (3, 3),
            &[0.0; 35],
            None,
            (1, 1),
            (1, 1),
            Padding::Same,
            Activation::None
        ),
        Err(ConvError::WeightLength { expected: 36, .. })
    ));
    assert!(PointwiseConv::new(3, 2, &[0.0; 6], Some(&[0.0; 3]), Activation::None).is_err());
    let layer = PointwiseConv::new(3, 2, &[0.0; 6], None, Activation::None).unwrap();
    assert!(matches!(
        layer.forward(&Hwc::zeros(2, 2, 4)),
        Err(ConvError::InputChannels {
            expected: 3,
            found: 4
        })
    ));
    assert!(layer
        .forward_residual(&Hwc::zeros(2, 2, 3), Some(&Hwc::zeros(2, 3, 2)))
        .is_err());
    assert!(DenseConv::new(
        1,
        1,
        (3, 3),
        &[0.0; 9],
        None,
        (0, 1),
        (1, 1),
        Padding::Same,
        Activation::None
    )
    .is_err());
}

#[test]
fn hwc_chw_round_trip() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let x = random_map(&mut rng, 3, 5, 7);
    let chw = x.to_chw();
    assert_eq!(chw[2 * 15 + 4], x.pixel(4, 0)[2]);
    assert_eq!(Hwc::from_chw(7, 3, 5, &chw).unwrap(), x);
}

#[test]
fn a_map_in_reused_storage_holds_zeros_whatever_the_storage_held() {
    let kept = vec![7.0f32; 64];
    let m = Hwc::zeros_in(2, 4, 4, kept);
    assert_eq!(m.data, vec![0.0; 32]);
    assert!(m.data.capacity() >= 64, "the storage was reused");
    assert_eq!(m, Hwc::zeros(2, 4, 4));
}

#[test]
fn every_kernel_writes_every_output_value_of_reused_storage() {
    // Storage full of NaN (and longer than needed) must give the same map as fresh storage:
    // `Hwc::sized_in` leaves stale values in place for the kernels to overwrite.
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let poisoned = || vec![f32::NAN; 4096];
    let x = random_map(&mut rng, 7, 9, 24);
    for act in ACTS {
        // Pointwise: tiled (whole vector blocks), direct (few inputs) and matrix-product paths.
        for (cin, cout) in [(24, 32), (24, 13)] {
            let xi = random_map(&mut rng, 7, 9, cin);
            let l =
                PointwiseConv::new(cin, cout, &random(&mut rng, cin * cout), None, act).unwrap();
            let r = random_map(&mut rng, 7, 9, cout);
            let fresh = l.forward_residual(&xi, Some(&r)).unwrap();
            let reused = l.forward_residual_in(&xi, Some(&r), poisoned()).unwrap();
            assert_eq!(fresh, reused, "pointwise {cin} -> {cout}");
        }
        let small = random_map(&mut rng, 7, 9, 3);
        for (input, cout, k) in [(&x, 16, 3), (&small, 8, 3), (&x, 5, 5)] {
            let cin = input.channels;
            let w = random(&mut rng, cout * cin * k * k);
            let l = DenseConv::new(
                cin,
                cout,
                (k, k),
                &w,
                None,
                (1, 1),
                (1, 1),
                Padding::Same,
                act,
            )
            .unwrap();
            assert_eq!(
                l.forward(input).unwrap(),
                l.forward_in(input, poisoned()).unwrap(),
                "dense {cin} -> {cout}, {k}x{k}"
            );
        }
        let w = random(&mut rng, 24 * 9);
        let l =
            DepthwiseConv::new(24, (3, 3), &w, None, (2, 2), (1, 1), Padding::Same, act).unwrap();
        assert_eq!(
            l.forward(&x).unwrap(),
            l.forward_in(&x, poisoned()).unwrap()
        );
    }
}
