//! The order samples are taken in: every light of a turntable step before the table moves
//! on, steps in order, so the table turns 180° once in total and never back.

use crate::rig::DirectionSet;

pub fn order(set: &DirectionSet) -> Vec<usize> {
    let mut order: Vec<usize> = (0..set.len()).collect();
    order.sort_by_key(|&n| {
        let s = set.sample(n);
        (s.step, s.light)
    });
    order
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_plan_takes_every_sample_once_and_moves_the_table_forward_only() {
        let set = DirectionSet::nominal(32, 40);
        let plan = order(&set);
        assert_eq!(plan.len(), 1280);
        let mut seen = plan.clone();
        seen.sort();
        assert_eq!(seen, (0..1280).collect::<Vec<_>>());
        let moves = plan.windows(2).filter(|w| set.sample(w[0]).step != set.sample(w[1]).step).count();
        assert_eq!(moves, 31);
        assert!(plan.windows(2).all(|w| set.sample(w[0]).step <= set.sample(w[1]).step));
    }
}
