set terminal pngcairo size 900,520
set output 'docs/results/regime-test/joint-indifferent-J6/tsr_rounds.png'
set title "Ordered packing (MuJoCo, pack-0123): TSR per round\nseeds 4001..4020, n = 200 paired episodes, 50 demos, 95% Wilson intervals\nregions J = 60 mm"
set xlabel 'round'
set ylabel 'TSR (%)'
set yrange [0:100]
set xrange [-0.2:1.2]
set xtics 1
set key outside right
set grid
set bars 2
plot 'docs/results/regime-test/joint-indifferent-J6/tsr_rounds.dat' index 0 using 1:2:3:4 with yerrorlines lw 2 title 'Base', 'docs/results/regime-test/joint-indifferent-J6/tsr_rounds.dat' index 1 using 1:2:3:4 with yerrorlines lw 2 title 'TraceFlow + 1 joint round'
reset
set terminal pngcairo size 900,520
set output 'docs/results/regime-test/joint-indifferent-J6/arms.png'
set title "Ordered packing (MuJoCo, pack-0123): TSR, WS, CSR per arm\nseeds 4001..4020, n = 200 paired episodes, 50 demos, 95% Wilson intervals\nregions J = 60 mm"
set ylabel '%'
set yrange [0:100]
set xrange [-0.5:1.5]
set grid ytics
set key outside right
set bars 3
set xtics rotate by -15
plot 'docs/results/regime-test/joint-indifferent-J6/arms.dat' using ($1-0.2):3:4:5:xtic(2) with yerrorbars pt 7 ps 1.5 lw 2 title 'TSR (up)', '' using 1:6:7:8 with yerrorbars pt 5 ps 1.5 lw 2 title 'WS (down)', '' using ($1+0.2):9:10:11 with yerrorbars pt 9 ps 1.5 lw 2 title 'CSR (up)'
