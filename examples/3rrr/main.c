/* The tutorial's controller side: the calibrated 3-RRR kinematics from kinematics.h
 * (`pmcalib export --result out/result.json --lang c --out kinematics.h`).
 *
 *     cc -std=c99 -Wall -Wextra -O2 -o main main.c -lm && ./main
 */
#include <stdio.h>

#include "kinematics.h"

int main(void)
{
    const int working[RRR3_N_WORKING] = {-1, -1, -1}; /* the robot file's [modes] working */
    const double pose[RRR3_N_POSE] = {10.0, -5.0, 0.1}; /* x, y (mm), phi (rad) */
    const double far[RRR3_N_POSE] = {200.0, 0.0, 0.0};
    const double start[RRR3_N_POSE] = {9.0, -4.0, 0.08}; /* e.g. the last pose solved */
    double joints[RRR3_N_JOINTS], back[RRR3_N_POSE];
    int status;

    status = rrr3_solve_inverse(pose, working, joints);
    if (status != RRR3_OK) {
        printf("inverse kinematics failed: status %d\n", status);
        return 1;
    }
    printf("joints  %.9f %.9f %.9f rad\n", joints[0], joints[1], joints[2]);

    /* no closed-form forward kinematics: Newton's method from a nearby pose */
    status = rrr3_newton_forward(joints, start, back);
    printf("pose    %.9f %.9f %.9f (status %d)\n", back[0], back[1], back[2], status);

    /* out of reach is a status, not a NaN surprise */
    status = rrr3_solve_inverse(far, working, joints);
    printf("far     status %d (RRR3_UNREACHABLE = %d)\n", status, RRR3_UNREACHABLE);
    return 0;
}
