use candle_core::{Device, Var};
use h2r_nn::{Rng, TensorRng};
fn main() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let mut rng = Rng::new(1);
    for (m, k, n) in [(64usize, 16usize, 16usize), (448, 48, 96), (2000, 64, 64), (64, 4000, 64)] {
        let a = Var::from_tensor(&rng.randn(&[m, k], &dev)?)?;
        let b = Var::from_tensor(&rng.randn(&[n, k], &dev)?)?;
        let y = a.as_tensor().matmul(&b.as_tensor().t()?)?;
        let g = y.sqr()?.sum_all()?.backward()?;
        let ga: Vec<f32> = g.get(a.as_tensor()).unwrap().flatten_all()?.to_vec1()?;
        let gb: Vec<f32> = g.get(b.as_tensor()).unwrap().flatten_all()?.to_vec1()?;
        let yv: Vec<f32> = y.flatten_all()?.to_vec1()?;
        let h = |v: &[f32]| v.iter().fold(0u64, |h, x| h.wrapping_mul(31).wrapping_add(x.to_bits() as u64));
        println!("{m}x{k}x{n}: y {:x} ga {:x} gb {:x}", h(&yv), h(&ga), h(&gb));
    }
    // batched
    let q = rng.randn(&[8, 112, 32], &dev)?;
    let kk = Var::from_tensor(&rng.randn(&[8, 224, 32], &dev)?)?;
    let s = q.matmul(&kk.as_tensor().t()?)?;
    let g = s.sqr()?.sum_all()?.backward()?;
    let gk: Vec<f32> = g.get(kk.as_tensor()).unwrap().flatten_all()?.to_vec1()?;
    println!("batched gk {:x}", gk.iter().fold(0u64, |h, x| h.wrapping_mul(31).wrapping_add(x.to_bits() as u64)));
    Ok(())
}
